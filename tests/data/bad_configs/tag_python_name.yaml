# bad: a Python name tag
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
vision: !!python/name:os.system
