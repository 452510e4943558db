# bad: negative lambda
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain: {kind: constant, lambda: -0.2}
