# The paper's section V.B task run with the true spatial parameters (compare with configs/sim.yaml).
# Copy this file for your lab and swap the drivers (see README "Drivers").
# Units are in the key names: _m metres, _deg degrees, _px pixels, _s seconds, _hz hertz.

robot:
  driver: sim                 # simulated arm integrating the commanded twist (usrobot drivers)
  control_rate_hz: 500        # like a UR e-Series
  latency_s: 0.008            # command latency
  max_linear_acc_m_s2: 1.0
  max_angular_acc_deg_s2: 360

image_source:
  driver: synthetic           # B-mode-like frames of the simulated phantom
  scanner_latency_s: 0.15     # each frame shows the world 0.15 s before its stamp, like a real scanner (not told
  scanner_latency_jitter_s: 0.005   # to the campaign: campaign.temporal_calibration measures it)
  fps_hz: 25                  # the paper's frame grabber
  render:
    style: bmode              # sections as the real B-mode crops (laterally elongated, an echo below); disk: round
    radius_px: 5              # wire section size (bmode: half the axial FWHM; lateral x bmode_aspect)
    seed: 3

probe:
  image_size_px: {rows: 576, cols: 768}
  image_center_px: {row: 288, col: 384}       # (u0, v0) of eq. (2)
  initial_calibration:                         # the TRUE parameters (the paper's second experiment)
    sx_m_per_px: 1.22e-4
    sy_m_per_px: 1.27e-4
    translation_m: [0.206, -0.007, 0.001]
    euler_xyz_deg: [1.7, -2.5, -3.7]

sim:
  seed: 1
  truth:                                       # what the campaign must recover (the paper's result)
    sx_m_per_px: 1.22e-4
    sy_m_per_px: 1.27e-4
    translation_m: [0.206, -0.007, 0.001]
    euler_xyz_deg: [1.7, -2.5, -3.7]
  start_pose: {translation_m: [0.30, 0.0, 0.20], euler_xyz_deg: [0, 0, 0]}
  phantom:
    crossing_m: [0.507401, -0.002775, 0.209198]   # base frame: 8 mm in front of the image at start
    wire1_direction: [0.35, 0.15, 1.0]
    wire2_direction: [-0.30, -0.25, 1.0]
    strings:                                    # straight string for the validation sweep (sec. V.C)
      - {point_m: [0.4954, 0.1022, 0.2092], direction: [0.15, -0.10, 1.0]}   # 12 cm beside the wires

vision: {}                    # extractor parameters (defaults suit synthetic and real B-mode frames)

servo:                        # the paper's first experiment (sec. V.B)
  target_px: {row: 144, col: 384}
  theta_u_deg: [0, 5, 15]
  gain: {kind: adaptive, lambda: 0.2, gain_at_zero: 0.8, gain_at_infinity: 0.3, slope_at_zero: 20}
  rank3_threshold_px: 5
  secondary_task_gate_px: 10     # translations only from 30 px of visual error until back under 10 px
  fusion_deadband_px: 0.5        # closer than this, steer the sections' midpoint (their labels are unreliable)
  convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5}
  timeout_s: 60
  max_lost_frames: 5
  estimator:
    f0: 1.0e+6                # weak prior: the slopes come from the data (F0 = f0 I4)
    theta0_wire1: [0.2, 0.2, 0, 0]
    theta0_wire2: [-0.2, -0.2, 0, 0]

safety:
  max_linear_m_s: 0.02
  max_angular_deg_s: 10
  max_linear_acc_m_s2: 0.5
  max_angular_acc_deg_s2: 200
  max_workspace_radius_m: 0.08   # sphere around the probe's start position
  max_tilt_deg: 45

campaign:
  generate: {count: 20, seed: 1, region_px: {row_min: 120, row_max: 460, col_min: 160, col_max: 610},
             max_tilt_deg: 20}
  hold_frames: 10
  start_search_m: 0.006   # one blob at the start: look for the sections apart up to 6 mm either way along the probe's normal
  servo:   # keys of the servo: block replaced for the campaign poses (the verification run keeps servo:)
    law: decoupled          # rotation from the orientation task alone; translations hold the sections on target
    gain: {kind: adaptive, gain_at_zero: 5, gain_at_infinity: 2, slope_at_zero: 2000, secondary: 2.0}
    secondary_task_gate_px: 0   # the decoupled law rotates from the start: its rotation never comes from L_s
    identity_dwell_frames: 4    # no second label swap within 4 frames (on the rough guess labels chattered)
    # each held frame within 1.5 px, their mean within 1 px: fused B-mode fits jitter ~1 px per frame
    convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5, frame_tolerance_px: 1.5}
  # from 6 samples on, servo with the calibration solved so far (better L_s and eq. (9) lever arm); the
  # safety envelope stays on probe.initial_calibration
  refine_model: {enabled: true, after_samples: 6, max_residual_rms_m: 0.001}
  on_failure: continue
  max_failures: 5
  verification: {enabled: true}
  # first phase: the scanner's time offset measured with the robot (usrobot latency's motion), unless
  # image_source.time_offset_s is set
  temporal_calibration: {enabled: true}
  validation: {enabled: true, duration_s: 16, start_offset_m: [0.0, 0.12, 0.0]}   # sweep over the string
