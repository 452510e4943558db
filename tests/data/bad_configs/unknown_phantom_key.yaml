# bad: misspelt key in sim.phantom
robot: {driver: sim}
image_source: {driver: synthetic}
sim:
  phantom: {crossing: [0.5, 0.0, 0.2]}
