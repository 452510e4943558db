# bad: negative pixel height
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
probe:
  initial_calibration:
    sx_m_per_px: -2.0e-4
    sy_m_per_px: 2.0e-4
    translation_m: [0.17, 0.0, 0.0]
    euler_xyz_deg: [0, 0, 0]
