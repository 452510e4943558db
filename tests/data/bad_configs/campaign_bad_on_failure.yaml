# bad: unknown failure policy
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  on_failure: retry
