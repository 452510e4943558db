# bad: robot block without 'driver:'
robot: {control_rate_hz: 500}
image_source: {driver: synthetic}
sim: {}
