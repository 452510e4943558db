# bad: a date where a duration goes
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  timeout_s: 2024-01-01
