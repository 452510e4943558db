# bad: negative speed limit
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
safety:
  max_linear_m_s: -0.02
