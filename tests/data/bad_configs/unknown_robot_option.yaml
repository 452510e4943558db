# bad: option the sim robot does not have
robot: {driver: sim, max_speed_m_s: 0.1}
image_source: {driver: synthetic}
sim: {}
