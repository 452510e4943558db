# bad: unknown fault kind
robot: {driver: sim}
image_source:
  driver: synthetic
  faults: [{kind: meteor_strike, at_s: 1.0}]
sim: {}
