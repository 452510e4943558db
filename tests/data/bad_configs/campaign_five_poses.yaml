# bad: 5 listed poses, 6 needed
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  poses:
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
