# bad: target pixel without its column
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  target_px: {row: 144}
