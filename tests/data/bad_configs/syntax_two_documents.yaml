# bad: two YAML documents in one config
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
---
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
