# bad: wire direction of zero length
robot: {driver: sim}
image_source: {driver: synthetic}
sim:
  phantom: {wire1_direction: [0, 0, 0]}
