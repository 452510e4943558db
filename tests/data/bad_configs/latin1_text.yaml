# bad: Latin-1, not UTF-8: déjà vu
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
