# bad: 'servos' is not a section
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servos: {timeout_s: 60}
