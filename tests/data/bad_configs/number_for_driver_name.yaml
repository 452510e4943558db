# bad: driver name is a number
robot: {driver: 5}
image_source: {driver: synthetic}
sim: {}
