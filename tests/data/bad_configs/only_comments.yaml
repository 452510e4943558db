# a config with nothing but comments
#robot: {driver: sim}
