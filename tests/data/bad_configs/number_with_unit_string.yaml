# bad: unit written into the value (the unit is in the key name)
robot: {driver: sim, latency_s: 8 ms}
image_source: {driver: synthetic}
sim: {}
