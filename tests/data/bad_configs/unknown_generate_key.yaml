# bad: misspelt key in campaign.generate
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  generate: {cnt: 20, seed: 1}
