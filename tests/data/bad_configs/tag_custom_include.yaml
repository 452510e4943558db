# bad: an application tag nobody constructs
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo: !include servo.yaml
