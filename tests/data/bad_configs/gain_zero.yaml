# bad: zero adaptive gain at zero error
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain: {kind: adaptive, gain_at_zero: 0, gain_at_infinity: 0.4}
