# bad: -inf in the initial calibration
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
probe:
  initial_calibration:
    sx_m_per_px: 2.0e-4
    sy_m_per_px: 2.0e-4
    translation_m: [-.inf, 0.0, 0.0]
    euler_xyz_deg: [0, 0, 0]
