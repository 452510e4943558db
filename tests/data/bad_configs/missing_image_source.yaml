# bad: no image_source section
robot: {driver: sim}
sim: {}
