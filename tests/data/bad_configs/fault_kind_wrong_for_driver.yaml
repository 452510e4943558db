# bad: the sim robot cannot blank frames
robot:
  driver: sim
  faults: [{kind: blank_frames, at_s: 1.0}]
image_source: {driver: synthetic}
sim: {}
