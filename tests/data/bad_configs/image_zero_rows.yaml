# bad: image with 0 rows
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
probe:
  image_size_px: {rows: 0, cols: 768}
