# bad: key indented deeper than its siblings
robot:
  driver: sim
    latency_s: 0.008
image_source: {driver: synthetic}
sim: {}
