# Perception config for the simulator's cloth_gathering task: green grains on a blue/white cloth.
# Grains are listed first so they win the pixels where the ranges could meet.
objects:
  - {id: 2, name: grains, material: 2, budget: 80, hsv: [[42, 90, 40, 78, 255, 255]], surface_offset: 0.0045}
  - {id: 1, name: cloth, material: 4, budget: 200, hsv: [[100, 140, 40, 130, 255, 255], [0, 0, 170, 180, 60, 255]]}
masks: hsv
sgbm: {depth_range: [0.45, 1.2]}
