# bad: infinite speed limit in a driver's options
robot: {driver: sim, max_linear_m_s: .inf}
image_source: {driver: synthetic}
sim: {}
