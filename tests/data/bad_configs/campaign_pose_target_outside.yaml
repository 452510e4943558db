# bad: the 7th listed pose targets a pixel outside the image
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
    - {target_px: {row: 200, col: 300}, theta_u_deg: [0, 5, 0]}
    - {target_px: {row: 100, col: 800}}
