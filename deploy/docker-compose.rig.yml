# A real rig: xArm-6 + ZED-2i instead of the simulator.
#   PF_XARM_ADDRESS=192.0.2.10 PF_API_TOKEN=... \
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.rig.yml up --build
# Put in ../config/: SN<serial>.conf (the ZED's factory calibration), extrinsics.yaml (T_base_cam),
# perception.yaml (objects, HSV colour ranges, particle budgets) and bridge.yaml (the fence).
# See the README section "Running on a real rig".
services:
  sim:
    profiles: ["simulator"]   # not started on a real rig

  perception:
    command: ["pf", "perception", "--scene", "demo", "--source", "zed", "--device", "/dev/video0",
              "--calibration", "/app/config/SN00000000.conf", "--extrinsics", "/app/config/extrinsics.yaml",
              "--objects", "/app/config/perception.yaml"]
    devices:
      - /dev/video0:/dev/video0
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../config:/app/config:ro

  bridge-left:
    command: ["pf", "robot-bridge", "--arm", "left", "--backend", "xarm", "--config", "/app/config/bridge.yaml"]
    environment:
      PF_MODE: client
      PF_CONNECT: '["tcp/zenoh:7447"]'
      PF_XARM_ADDRESS: ${PF_XARM_ADDRESS:?set PF_XARM_ADDRESS to the xArm controller's IP}
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../config:/app/config:ro
