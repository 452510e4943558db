# bad: both listed and generated poses
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  generate: {count: 20}
  poses:
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
