# Perception config for the simulator's cloth task. Cloth: blue (H ~115, S > 40 also in shade) / white (S < 70,
# V > 120) checker; the table is brown (H ~14, S ~125, V < 125), the tool bluish grey (S ~27, V < 100).
objects:
  - {id: 1, name: cloth, material: 4, budget: 200, hsv: [[100, 40, 35, 130, 255, 255], [0, 0, 120, 180, 70, 255]]}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}]
