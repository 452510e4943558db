# bad: misspelt extractor key
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
vision: {threshhold_mode: otsu}
