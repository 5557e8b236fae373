# Perception config for the simulator's granular task. Grains: green spheres (H ~63), radius
# 3.5-4.5 mm; particles are grain centres.
objects:
  - {id: 1, name: grains, material: 2, budget: 150, hsv: [[42, 90, 40, 78, 255, 255]], surface_offset: 0.004}
masks: hsv
sgbm: {depth_range: [0.45, 1.2]}
