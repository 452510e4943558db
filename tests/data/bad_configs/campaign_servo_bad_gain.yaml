# bad: a negative gain in the campaign's servo overrides
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  servo:
    gain: {kind: constant, lambda: -1}
