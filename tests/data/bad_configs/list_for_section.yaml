# bad: servo section is a list
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo: [144, 384]
