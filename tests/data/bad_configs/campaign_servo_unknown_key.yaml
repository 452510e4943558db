# bad: misspelt key in the campaign's servo overrides
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  servo: {law: decoupled, gain: {kind: adaptive, secondary: 2.0}, fusion_deadband: 0.5}
