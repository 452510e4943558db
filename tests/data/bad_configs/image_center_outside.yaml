# bad: image center (u0, v0) right of the last column
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
probe:
  image_size_px: {rows: 576, cols: 768}
  image_center_px: {row: 288, col: 900}
