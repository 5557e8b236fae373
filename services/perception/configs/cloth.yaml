# Perception config for the simulator's cloth task. Cloth: blue (H ~115) / white (S < 60,
# V > 170) checker; the table is darker (V < 125) and the background black.
objects:
  - {id: 1, name: cloth, material: 4, budget: 200, hsv: [[100, 140, 40, 130, 255, 255], [0, 0, 170, 180, 60, 255]]}
masks: hsv
sgbm: {depth_range: [0.45, 1.2]}
