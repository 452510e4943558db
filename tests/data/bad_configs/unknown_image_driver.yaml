# bad: no such image source driver
robot: {driver: sim}
image_source: {driver: epiphan}
sim: {}
