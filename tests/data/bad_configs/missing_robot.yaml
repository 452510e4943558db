# bad: no robot section
image_source: {driver: synthetic}
sim: {}
