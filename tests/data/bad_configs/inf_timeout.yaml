# bad: infinite timeout
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  timeout_s: .inf
