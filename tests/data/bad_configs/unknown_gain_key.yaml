# bad: misspelt gain key
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain: {kind: constant, lamda: 0.2}
