# bad: lambda is NaN
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo:
  gain: {lambda: .nan}
