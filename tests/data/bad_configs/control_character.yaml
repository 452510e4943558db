# bad: a BEL control character
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
recording_dir: "run"
