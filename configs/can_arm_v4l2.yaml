# An arm of CiA 402 joint drives on a CAN bus (canopen402) holding the probe, and the scanner's video output
# on a V4L2 frame grabber. Copy it and set every value marked SET from your drives' manuals and your arm.
# `usrobot check` validates it without any device; `usrobot servo` / `usrobot run` open them.
# Needs the extra: pip install '.[can]'. Bring the bus up first, e.g.
#   sudo ip link set can0 up type can bitrate 1000000
# No `sim:` block: wall clock, the control cycle runs in a thread at control_rate_hz. Every option:
# docs/drivers_can.md (configs/sim_can.yaml is the same driver on simulated drives). Units in key names.

robot:
  driver: canopen402
  interface: socketcan        # SET: python-can interface: socketcan, pcan, kvaser, slcan (serial adapter), ...
  channel: can0               # SET: can0, PCAN_USBBUS1, /dev/ttyACM0@115200 (slcan), ...
  bitrate: 1000000            # SET: the bus's bit rate
  control_rate_hz: 250        # SYNC / RPDO rate; written to 0x60C2 (interpolation period) in mode 9
  mode: 9                     # 9 cyclic synchronous velocity; 3 profile velocity if your drives lack 9
  heartbeat_period_ms: 50     # producer time written to each drive (0x1017)
  heartbeat_timeout_s: 0.25   # a silent node for this long is a fault: every drive quick-stops
  pdo_timeout_s: 0.1          # no TPDO this long after SYNC is a fault
  command_timeout_s: 0.5      # no command from the loop this long: the cycle sends zero velocity
  quick_stop_deceleration_deg_s2: 720   # 0x6085, in the drive's velocity unit per second
  quick_stop_option: 6        # 0x605A: 6 = quick-stop ramp, stay powered at rest; 2 = the ramp, then disabled
  master_node_id: 127         # SET if 127 is taken: the master's heartbeat goes out as 0x700 + this id
  master_heartbeat_period_ms: 20    # sent by the control cycle: if usrobot dies or hangs, it stops
  master_heartbeat_timeout_ms: 100  # written to each drive (0x1016, with 0x6007 = quick stop): the drives stop
                                    # by themselves this long after the master's last heartbeat
  standstill_tolerance_counts: 8    # encoder jitter still counted as at rest when closing
  # eds_file: drives.eds      # SET if your drives need their own object dictionary (path from this file)
  joints:                     # SET: base -> flange, from the drives' and gearboxes' data sheets
    - {node_id: 1, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: -90.0,
       max_position_deg: 90.0, max_velocity_deg_s: 30}
    - {node_id: 2, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: -180.0,
       max_position_deg: 0.0, max_velocity_deg_s: 30}
    - {node_id: 3, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: -170.0,
       max_position_deg: -10.0, max_velocity_deg_s: 30}
    - {node_id: 4, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: -180.0,
       max_position_deg: 180.0, max_velocity_deg_s: 45}
    - {node_id: 5, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: 10.0,
       max_position_deg: 170.0, max_velocity_deg_s: 45}
    - {node_id: 6, counts_per_rev: 131072, gear_ratio: 101, direction: 1, min_position_deg: -180.0,
       max_position_deg: 180.0, max_velocity_deg_s: 45}
    # SET per joint the unit of the drive's 0x60FF (checked against its 0x60A9 at open; a mismatch is refused):
    # velocity_unit: counts_per_s (default) | rpm | rev_per_s, velocity_unit_exponent: -3 for 0.001 rpm, and
    # acceleration_unit_code: 0x........ if the drive reports 0x60AA for rpm/s in its own code (see its manual)
  dh:                         # SET: your arm's standard DH table (here a UR5e); encoder zero offsets go
    - {a_m: 0.0,     d_m: 0.1625, alpha_deg: 90.0, theta_offset_deg: 0.0}    # into theta_offset_deg
    - {a_m: -0.425,  d_m: 0.0,    alpha_deg: 0.0,  theta_offset_deg: 0.0}
    - {a_m: -0.3922, d_m: 0.0,    alpha_deg: 0.0,  theta_offset_deg: 0.0}
    - {a_m: 0.0,     d_m: 0.1333, alpha_deg: 90.0, theta_offset_deg: 0.0}
    - {a_m: 0.0,     d_m: 0.0997, alpha_deg: -90.0, theta_offset_deg: 0.0}
    - {a_m: 0.0,     d_m: 0.0996, alpha_deg: 0.0,  theta_offset_deg: 0.0}
  flange_T_ee: {translation_m: [0.0, 0.0, 0.0], euler_xyz_deg: [0, 0, 0]}   # the `ee` frame of the run
  damping: 0.05               # damped least squares, only near singularities

image_source:
  driver: v4l2
  device: /dev/video0         # SET: the grabber (`v4l2-ctl --list-devices`)
  width_px: 720               # SET: e.g. a PAL composite grabber, 720 x 576 at 25 Hz
  height_px: 576
  fps_hz: 25
  fourcc: YUYV
  crop: {row: 0, col: 0, rows: 576, cols: 720}   # SET: the ultrasound picture; = probe.image_size_px

probe:
  image_size_px: {rows: 576, cols: 720}
  image_center_px: {row: 288, col: 360}        # (u0, v0) of eq. (2): the picture's middle
  initial_calibration:                         # SET: a rough guess, refined by the campaign
    sx_m_per_px: 1.2e-4                        # depth / rows, from the scanner's depth setting
    sy_m_per_px: 1.2e-4
    translation_m: [0.17, 0.0, 0.0]            # ee -> image origin, with a ruler
    euler_xyz_deg: [0.0, 0.0, 0.0]

vision: {}

servo:
  target_px: {row: 144, col: 360}
  theta_u_deg: [0, 5, 15]
  gain: {kind: adaptive, lambda: 0.2, gain_at_zero: 0.8, gain_at_infinity: 0.3, slope_at_zero: 20}
  convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5}
  timeout_s: 60

safety:
  max_linear_m_s: 0.02
  max_angular_deg_s: 10
  workspace: {min_m: [0.2, -0.3, 0.05], max_m: [0.7, 0.3, 0.5]}   # SET: probe origin box over the water tank
  max_workspace_radius_m: 0.08
  max_tilt_deg: 30

campaign:
  generate: {count: 20, seed: 1, region_px: {row_min: 120, row_max: 460, col_min: 150, col_max: 570},
             max_tilt_deg: 15}
  hold_frames: 10
  servo:   # the campaign poses' servo, as measured in simulation (docs/benchmarks.md); not yet on hardware
    law: decoupled
    gain: {kind: adaptive, gain_at_zero: 5, gain_at_infinity: 2, slope_at_zero: 2000, secondary: 2.0}
    secondary_task_gate_px: 0
    fusion_deadband_px: 0.5
    identity_dwell_frames: 4
    convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5, frame_tolerance_px: 1.5}
  refine_model: {enabled: true, after_samples: 6, max_residual_rms_m: 0.001}
  verification: {enabled: true}
  # first phase: the scanner's time offset measured with the robot (usrobot latency's motion, about 15 s),
  # unless image_source.time_offset_s is set (then it is used as measured before)
  temporal_calibration: {enabled: true}
  validation: {enabled: true, duration_s: 16, start_offset_m: [0.0, 0.12, 0.0]}   # SET: your straight string
# recording_dir: ../recordings/can_arm_session1   # record every frame with its pose (configs/replay.yaml)
