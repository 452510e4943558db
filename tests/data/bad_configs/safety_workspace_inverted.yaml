# bad: workspace box with min above max
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
safety:
  workspace: {min_m: [0.2, -0.2, 0.0], max_m: [0.6, -0.3, 0.4]}
