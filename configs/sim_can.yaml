# configs/sim.yaml with the arm replaced by six CiA 402 joint drives on python-can's virtual CAN bus: every
# motion goes through NMT, SDO set-up, RPDO / SYNC / TPDO frames and the drives' state machine, and the
# simulated drives move the simulated world's arm. The robot block is the real canopen402 driver, which does
# not know the drives are simulated: the sim world starts them on the same channel (sim.can_drives, sharing
# the robot block's joints and DH table through YAML anchors). Everything else is configs/sim.yaml's.
# For a real CAN arm start from configs/can_arm_v4l2.yaml instead.
# Units are in the key names: _m metres, _deg degrees, _px pixels, _s seconds, _hz hertz.

robot:
  driver: canopen402          # an arm of CiA 402 joint drives over CANopen (extra `can`), see docs/drivers_can.md
  interface: virtual          # python-can's in-process bus (a real arm: socketcan, pcan, kvaser, slcan, ...)
  channel: &channel usrobot-sim-can   # virtual channel name: one per running process
  control_rate_hz: 250        # SYNC / RPDO rate
  mode: 9                     # 9 cyclic synchronous velocity, 3 profile velocity
  heartbeat_period_ms: 50     # producer time written to each drive (0x1017)
  heartbeat_timeout_s: 0.25   # as on a real bus: on the simulated clock heartbeats age in simulated time, and
  pdo_timeout_s: 0.1          # a missing TPDO is one the simulated bus did not bring (a loaded machine is slower, not different)
  master_heartbeat_period_ms: 20    # the master's heartbeat, sent by the control cycle
  master_heartbeat_timeout_ms: 100  # each drive quick-stops without it for this long (0x1016, 0x6007 = 3)
  quick_stop_option: 6        # 0x605A: quick-stop ramp (quick_stop_deceleration_deg_s2), then powered at rest
  joints: &joints             # base -> flange; 17-bit encoders behind 101:1 gears, drives in 0.001 rpm
    - {node_id: 1, counts_per_rev: 131072, gear_ratio: 101, direction: 1,  min_position_deg: -93.6,
       max_position_deg: 146.4, max_velocity_deg_s: 60,
       velocity_unit: rpm, velocity_unit_exponent: -3}
    - {node_id: 2, counts_per_rev: 131072, gear_ratio: 101, direction: -1, min_position_deg: -225.0,
       max_position_deg: -45.0, max_velocity_deg_s: 60,
       velocity_unit: rpm, velocity_unit_exponent: -3}
    - {node_id: 3, counts_per_rev: 131072, gear_ratio: 101, direction: 1,  min_position_deg: -170.0,
       max_position_deg: -15.0, max_velocity_deg_s: 60,
       velocity_unit: rpm, velocity_unit_exponent: -3}
    - {node_id: 4, counts_per_rev: 131072, gear_ratio: 101, direction: -1, min_position_deg: 46.9,
       max_position_deg: 286.9, max_velocity_deg_s: 90,
       velocity_unit: rpm, velocity_unit_exponent: -3}
    - {node_id: 5, counts_per_rev: 131072, gear_ratio: 101, direction: 1,  min_position_deg: 15.0,
       max_position_deg: 165.0, max_velocity_deg_s: 90,
       velocity_unit: rpm, velocity_unit_exponent: -3}
    - {node_id: 6, counts_per_rev: 131072, gear_ratio: 101, direction: -1, min_position_deg: -56.4,
       max_position_deg: 183.6, max_velocity_deg_s: 90,
       velocity_unit: rpm, velocity_unit_exponent: -3}
  dh: &dh                     # Universal Robots UR5e, standard DH (base -> flange)
    - {a_m: 0.0,     d_m: 0.1625, alpha_deg: 90.0}
    - {a_m: -0.425,  d_m: 0.0,    alpha_deg: 0.0}
    - {a_m: -0.3922, d_m: 0.0,    alpha_deg: 0.0}
    - {a_m: 0.0,     d_m: 0.1333, alpha_deg: 90.0}
    - {a_m: 0.0,     d_m: 0.0997, alpha_deg: -90.0}
    - {a_m: 0.0,     d_m: 0.0996, alpha_deg: 0.0}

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
  initial_calibration:                         # the controller's rough guess (paper V.B)
    sx_m_per_px: 2.0e-4
    sy_m_per_px: 2.0e-4
    translation_m: [0.17, 0.0, 0.0]
    euler_xyz_deg: [0.0, 0.0, 0.0]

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
  can_drives:                  # the simulated hardware: CiA 402 drives on the robot's virtual channel
    channel: *channel
    joints: *joints            # the arm is what the robot block says it is
    dh: *dh
    # joint angles at power-up: the flange is then at start_pose, (0.30, 0, 0.20) m with the base's
    # orientation, to 2 um; elbow up, wrist 2 at 90 deg (far from the singularities; docs/drivers_can.md)
    initial_joints_deg: [26.381, -131.167, -125.762, 166.929, 90.0, 63.619]
    # strict drives, like demanding hardware: TPDO COB-IDs that allow RTR refused (SDO abort 0x06090030), no
    # PDO 3/4, a slow mode switch, +-1 count of encoder jitter, and an adapter whose SYNC overtakes the last
    # two RPDOs sent with it; every drive honours its heartbeat consumer (0x1016) and 0x6007 / 0x605A
    pdos: 2
    refuse_rtr_tpdo: true
    mode_switch_s: 0.02        # wall time before 0x6061 shows the new mode
    position_noise_counts: 1
    adapter_tx_mailboxes: 3
    faults: []                 # faults of the simulated hardware, e.g. [{kind: emcy, at_s: 30, node_id: 3}]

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
    forgetting: 0.99          # per frame: about 4 s of memory, the rough calibration distorts older points

safety:
  max_linear_m_s: 0.02
  max_angular_deg_s: 10
  max_linear_acc_m_s2: 0.5
  max_angular_acc_deg_s2: 200
  max_workspace_radius_m: 0.08   # sphere around the probe's start position
  max_tilt_deg: 45

campaign:
  generate: {count: 20, seed: 1, region_px: {row_min: 120, row_max: 460, col_min: 160, col_max: 610},
             max_tilt_deg: 15}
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

sweep:                        # usrobot sweep: a linear scan over the validation string, recorded as a PLUS sequence
  kind: linear                # linear | tilt (fan sweep about the probe's lateral axis) | validation (sec. V.C motion)
  length_m: 0.03
  speed_m_s: 0.005
  start_offset_m: [0.0, 0.12, 0.0]   # from the start pose to above the string (moved there first, guarded)
