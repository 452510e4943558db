# bad: image 100000 columns wide
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
probe:
  image_size_px: {rows: 576, cols: 100000}
