# A Universal Robots e-Series arm (ur_rtde) holding the probe, the scanner's images from PLUS Server (or any
# OpenIGTLink server) over the network, and a dead-man switch on a serial adapter. Copy it and set every value
# marked SET for your lab. `usrobot check` validates it without any device; `usrobot servo` / `usrobot run` open
# them. Needs the extras: pip install '.[ur,serial,igtl]'. No `sim:` block: the run is on the wall clock, paced by
# the frames. PLUS Server's side: docs/plus_slicer.md "PLUS Server -> usrobot". Options of each driver:
# docs/drivers_io.md. Units: _m metres, _deg degrees, _px pixels, _s, _hz.

robot:
  driver: ur_rtde
  host: 192.168.1.10          # SET: your controller's address (or URSim's); USROBOT_UR_HOST for live tests
  frequency_hz: 500           # RTDE rate: 500 for e-Series, 125 for CB3
  tcp_xyz_m: [0.0, 0.0, 0.0]  # TCP = the `ee` frame the calibration is expressed in; the flange here,
  tcp_rotvec_rad: [0.0, 0.0, 0.0]   # so the campaign finds flange -> image (ee_T_probe)
  tcp_mode: set               # set it at open and read it back; `check` only compares with the pendant's
  acceleration_m_s2: 1.0      # speedL linear acceleration limit (the library's 0.25 lags ~0.2 s at 5 cm/s)
  angular_acceleration_deg_s2: 90   # angular limit; speedL gets min(1.0, 1.57 rad/s^2) = 1.0 for both parts
  watchdog_min_hz: 10         # the program stops if the driver process stops for 0.1 s (kept alive between
                              # commands by the driver itself); use 2-5 on a loaded PC
  command_timeout_s: 0.1      # the driver stops the arm when no twist came for 0.1 s (3 frames at 30 fps)
  max_linear_m_s: 0.05        # driver-side speed clamp (the safety: block below clamps first)
  max_angular_deg_s: 20

image_source:
  driver: igtl
  host: 127.0.0.1             # SET: the PC running PLUS Server (its <PlusOpenIGTLinkServer>)
  port: 18944                 # PLUS Server's default ListeningPort
  device_name: Image_Reference   # the image stream PLUS sends (its OutputChannelId's image, in Reference)
  timeout_s: 2.0              # PLUS sends a keep-alive every 0.25 s: 2 s of silence is a lost link
  fps_hz: 30                  # SET: the scanner's frame rate (unset: measured from the first frames)
  crop: {row: 0, col: 0, rows: 576, cols: 768}   # SET: the ultrasound picture inside the streamed image;
                                                 # rows x cols must equal probe.image_size_px
enable_switch:
  driver: serial
  port: /dev/ttyUSB0          # SET: the adapter the switch is wired to (normally-open contact RTS -> CTS)
  mode: cts                   # motion only while CTS is asserted; release or a pulled cable stops the arm
  latch: true                 # a release stays latched until the next run

probe:
  image_size_px: {rows: 576, cols: 768}        # the cropped picture
  image_center_px: {row: 288, col: 384}        # (u0, v0) of eq. (2): the picture's middle, as in the paper
  initial_calibration:                         # SET: a rough guess, refined by the campaign
    sx_m_per_px: 1.2e-4                        # depth / rows, from the scanner's depth setting
    sy_m_per_px: 1.2e-4                        # width / cols
    translation_m: [0.17, 0.0, 0.0]            # flange -> image origin, with a ruler
    euler_xyz_deg: [0.0, 0.0, 0.0]

vision: {}                    # extractor defaults suit B-mode frames of two wires in water

servo:
  target_px: {row: 144, col: 384}
  theta_u_deg: [0, 5, 15]
  gain: {kind: adaptive, lambda: 0.2, gain_at_zero: 0.8, gain_at_infinity: 0.3, slope_at_zero: 20}
  convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5}
  timeout_s: 60
  max_lost_frames: 5

safety:
  max_linear_m_s: 0.02
  max_angular_deg_s: 10
  max_linear_acc_m_s2: 0.5
  max_angular_acc_deg_s2: 200
  workspace: {min_m: [0.2, -0.3, 0.05], max_m: [0.7, 0.3, 0.5]}   # SET: probe origin box over the water tank
  max_workspace_radius_m: 0.08   # sphere around the probe's start position
  max_tilt_deg: 30

campaign:
  generate: {count: 20, seed: 1, max_tilt_deg: 15}
  hold_frames: 10
  servo:   # the campaign poses' servo, as measured in simulation (docs/benchmarks.md); not yet on hardware
    law: decoupled
    gain: {kind: adaptive, gain_at_zero: 5, gain_at_infinity: 2, slope_at_zero: 2000, secondary: 2.0}
    secondary_task_gate_px: 0
    fusion_deadband_px: 0.5
    identity_dwell_frames: 4
    convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5, frame_tolerance_px: 1.5}
  refine_model: {enabled: true, after_samples: 6, max_residual_rms_m: 0.001}
  on_failure: continue
  max_failures: 5
  verification: {enabled: true}
  # first phase: the scanner's time offset measured with the robot (usrobot latency's motion, about 15 s),
  # unless image_source.time_offset_s is set (then it is used as measured before)
  temporal_calibration: {enabled: true}
  validation: {enabled: true, duration_s: 16, start_offset_m: [0.0, 0.12, 0.0]}   # SET: where your straight
                                                                                     # string is from the start
# recording_dir: ../recordings/ur5e_session1   # record every frame with its pose, for configs/replay.yaml
