# bad: negative initial covariance f0
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  estimator: {f0: -1000}
