# bad: a tab inside a nested block
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain:
  	lambda: 0.2
