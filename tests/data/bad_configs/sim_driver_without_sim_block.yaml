# bad: simulated drivers but no sim: block
robot: {driver: sim}
image_source: {driver: synthetic}
