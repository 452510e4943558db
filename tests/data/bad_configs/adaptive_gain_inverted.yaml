# bad: adaptive gain higher far from zero than at zero
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain: {kind: adaptive, gain_at_zero: 0.4, gain_at_infinity: 2.0}
