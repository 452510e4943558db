# bad: 2.5 frames
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  convergence: {hold_frames: 2.5}
