# Perception config for the simulator's rope_maneuver task: a cyan rope and a red/yellow box.
objects:
  - {id: 1, name: rope, material: 3, budget: 150, hsv: [[78, 110, 50, 100, 255, 255]], surface_offset: 0.005, completion: tube}
  - {id: 2, name: box, material: 1, budget: 150, hsv: [[0, 165, 30, 32, 255, 255]], completion: box}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}, {arm: right, shape: gripper, radius: 0.012, heights: [0.005, 0.025]}]
