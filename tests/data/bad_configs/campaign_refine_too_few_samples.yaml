# bad: a servo-model solve from 3 samples (11 unknowns need at least 4)
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  refine_model: {after_samples: 3}
