# Perception config for the simulator's rope_sweeping task: a cyan rope and green grains.
objects:
  - {id: 1, name: rope, material: 3, budget: 150, hsv: [[78, 110, 50, 100, 255, 255]], surface_offset: 0.005, completion: tube}
  - {id: 2, name: grains, material: 2, budget: 100, hsv: [[25, 100, 40, 80, 255, 255]], surface_offset: 0.0045, open_px: 0}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}, {arm: right, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}]
