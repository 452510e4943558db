# bad: generated targets may fall below the image
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  generate:
    region_px: {row_min: 120, row_max: 700, col_min: 160, col_max: 610}
