# bad: quoted string never closed
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
recording_dir: 'runs/today
