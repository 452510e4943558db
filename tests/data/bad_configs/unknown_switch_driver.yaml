# bad: no such enable switch driver
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
enable_switch: {driver: footpedal}
