# bad: a list, not a mapping of sections
- robot: {driver: sim}
- image_source: {driver: synthetic}
