# bad: theta-u with two components
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  theta_u_deg: [0, 5]
