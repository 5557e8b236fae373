# Perception config for the simulator's cloth_gathering task: green grains on a blue/white cloth.
# Grains are listed first so they win the pixels where the ranges could meet.
objects:
  - {id: 2, name: grains, material: 2, budget: 80, hsv: [[42, 60, 40, 88, 255, 255]], surface_offset: 0.0045, open_px: 0}
  - {id: 1, name: cloth, material: 4, budget: 200, hsv: [[100, 40, 35, 130, 255, 255], [0, 0, 120, 180, 70, 255]]}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}]
