# bad: NaN target row
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  target_px: {row: .NaN, col: 384}
