# bad: the robot section twice (the second would silently win)
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
robot: {driver: sim, latency_s: 0.5}
