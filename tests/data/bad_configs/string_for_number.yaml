# bad: a word where a number goes
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  timeout_s: sixty
