# bad: a lone string
usrobot
