# bad: flow mapping never closed
robot: {driver: sim
image_source: {driver: synthetic}
sim: {}
