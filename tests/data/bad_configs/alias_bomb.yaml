# bad: exponential alias expansion (billion laughs) where the poses go
robot: {driver: sim}
image_source: {driver: synthetic}
sim: {}
campaign:
  poses: [&l7 [&l6 [&l5 [&l4 [&l3 [&l2 [&l1 [&l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol], *l0, *l0, *l0, *l0, *l0, *l0, *l0, *l0, *l0], *l1, *l1, *l1, *l1, *l1, *l1, *l1, *l1, *l1], *l2, *l2, *l2, *l2, *l2, *l2, *l2, *l2, *l2], *l3, *l3, *l3, *l3, *l3, *l3, *l3, *l3, *l3], *l4, *l4, *l4, *l4, *l4, *l4, *l4, *l4, *l4], *l5, *l5, *l5, *l5, *l5, *l5, *l5, *l5, *l5], *l6, *l6, *l6, *l6, *l6, *l6, *l6, *l6, *l6], *l7, *l7, *l7, *l7, *l7, *l7, *l7, *l7, *l7]
