# bad: infinite extractor parameter
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
vision: {max_jump_px: .inf}
