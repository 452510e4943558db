# Offline work on a recorded session: the frames (and the pose recorded with each) of an earlier run are
# served again by the `files` source, e.g. to tune the `vision:` block or to debug the servo loop without
# the arm. The images do not react to motion: the simulated arm only stands in for the robot.
#
# Record a session: add `recording_dir: ../recordings/session1` (a new folder, relative to the config's
# folder) to any config, e.g. a copy of configs/sim.yaml or configs/ur5e_v4l2.yaml in this folder, and run
#   usrobot servo THAT.yaml --out out/servo
# The folder then holds session.json, one lossless PNG per grabbed frame and frames.jsonl (index, timestamp,
# PNG, base_T_ee of the robot at grab time). Options of `files`: docs/drivers_io.md.

robot:
  driver: sim                 # stands in for the arm (a sim driver needs the `sim:` block below)
  control_rate_hz: 500

image_source:
  driver: files
  path: ../recordings/session1   # SET: the recorded session folder (relative to this file's folder)
  kind: session               # auto would also find it (the folder has frames.jsonl)
  realtime: true              # at the recorded timestamps on the run's (here simulated) clock
  loop: false                 # the end of the recording ends the run (image source lost, exit 4)

probe:                        # as in the config that recorded the session
  image_size_px: {rows: 576, cols: 768}
  image_center_px: {row: 288, col: 384}
  initial_calibration:
    sx_m_per_px: 2.0e-4
    sy_m_per_px: 2.0e-4
    translation_m: [0.17, 0.0, 0.0]
    euler_xyz_deg: [0.0, 0.0, 0.0]

sim:                          # simulated clock and the stand-in arm's start pose; its phantom is never seen
  start_pose: {translation_m: [0.30, 0.0, 0.20], euler_xyz_deg: [0, 0, 0]}

vision: {}                    # the block to tune on the recorded frames

servo:
  target_px: {row: 144, col: 384}
  theta_u_deg: [0, 5, 15]
  max_delay_s: 0                # the recorded frames do not react to the stand-in arm: no loop delay to bound
  convergence: {tolerance_px: 1.0, theta_u_tolerance_deg: 0.5, hold_frames: 5}
  predict_features: false     # the stand-in arm does not move the recorded frames: the extractor on the images alone
  timeout_s: 60
