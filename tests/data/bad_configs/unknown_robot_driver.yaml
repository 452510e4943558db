# bad: no such robot driver
robot: {driver: kuka_iiwa}
image_source: {driver: synthetic}
sim: {}
