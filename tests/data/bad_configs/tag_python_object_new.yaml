# bad: a Python object tag at the top
!!python/object/new:subprocess.Popen [["touch", "usrobot_corpus_pwned"]]
