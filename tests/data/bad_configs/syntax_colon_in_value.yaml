# bad: a second ': ' on one line
robot: driver: sim
image_source: {driver: synthetic}
sim: {}
