# Perception config for the simulator's granular task. Grains: green spheres (H ~63), radius
# 3.5-4.5 mm; particles are grain centres.
objects:
  - {id: 1, name: grains, material: 2, budget: 150, hsv: [[42, 90, 40, 80, 255, 255]], surface_offset: 0.004, open_px: 0}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: flat, half_width: 0.0475}]  # pose from pf/robot/left/state
