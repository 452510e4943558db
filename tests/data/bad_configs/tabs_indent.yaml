# bad: indented with a tab
robot:
	driver: sim
image_source: {driver: synthetic}
sim: {}
