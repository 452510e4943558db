# bad: robot section left empty (null)
robot:
image_source: {driver: synthetic}
sim: {}
