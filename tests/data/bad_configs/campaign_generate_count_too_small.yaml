# bad: 3 generated poses
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  generate: {count: 3}
