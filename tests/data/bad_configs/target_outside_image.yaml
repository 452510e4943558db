# bad: servo target below the last row
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  target_px: {row: 600, col: 384}
