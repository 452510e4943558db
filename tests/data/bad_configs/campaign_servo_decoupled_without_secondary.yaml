# bad: the decoupled law for the campaign poses without the orientation task's own gain
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  servo: {law: decoupled}
