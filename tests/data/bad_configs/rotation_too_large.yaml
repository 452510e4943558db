# bad: desired rotation of 120 deg
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  theta_u_deg: [0, 0, 120]
