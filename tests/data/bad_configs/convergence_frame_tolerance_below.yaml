# bad: each frame allowed less than the tolerance of the frames' mean
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  convergence: {tolerance_px: 1.0, frame_tolerance_px: 0.5}
