# Perception config for the simulator's box_pushing task (colours from services/sim/mjcf.py).
# Box: red/yellow checker (H 0..32, S > 165); table: brown wood (H ~14, S ~125); pusher: grey.
objects:
  - {id: 1, name: box, material: 1, budget: 150, hsv: [[0, 165, 30, 32, 255, 255]], completion: box}
masks: hsv
sgbm: {depth_range: [0.5, 1.0]}  # the rig sees the workspace at 0.55-0.86 m
tools: [{arm: left, shape: cylinder, radius: 0.0125}]  # pose from pf/robot/left/state
