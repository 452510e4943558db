# bad: unknown key two levels into the image source
robot: {driver: sim}
image_source:
  driver: synthetic
  render: {radius: 5}
sim: {}
