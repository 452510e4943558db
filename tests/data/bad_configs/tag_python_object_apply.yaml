# bad: a Python tag; safe_load must refuse it and run nothing
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
servo: !!python/object/apply:os.system ["touch usrobot_corpus_pwned"]
