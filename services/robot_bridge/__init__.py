"""Robot bridge: the only process that moves an arm (SPEC section 5).

Modules, read in this order: `kinematics` (xArm-6 URDF, FK, DLS IK), `robot` (the Robot
interface and its errors), `sim_backend` and `xarm_backend`, `safety` (every check a command
passes), `settings`, `service` (the Zenoh wiring), `cli` (`pf robot-bridge`).
"""
