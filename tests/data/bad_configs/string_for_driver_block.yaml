# bad: driver block given as a bare name
robot: sim
image_source: {driver: synthetic}
sim: {}
