# Perception config for the simulator's rope task. Rope: cyan (H ~90); particles are centreline
# points, so the seen surface is pushed back by the rope radius (4-6 mm) and projected onto the
# local centreline ("tube").
objects:
  - {id: 1, name: rope, material: 3, budget: 150, hsv: [[78, 110, 50, 100, 255, 255]], surface_offset: 0.005, completion: tube}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: cylinder, radius: 0.0125}]  # pose from pf/robot/left/state
