# ParticleFormer on Docker: a zenohd router and one container per service.
#   .venv/bin/pf credentials --out .pf/credentials     # once: logins and access control
#   docker compose -f deploy/docker-compose.yml up --build
# The commands are the ones `pf up --task box_pushing` runs locally (tests/launcher checks it);
# transport comes from the environment: client mode, connecting to the router by name, logging in
# as the service's identity with the one secret mounted into its container. The router checks
# every login and applies deny-by-default access control (services/common/security.py); its
# port is published on the host's loopback only.
# Real rig: add -f deploy/docker-compose.rig.yml. CUDA world model: add -f deploy/docker-compose.cuda.yml.
# Across hosts: add -f deploy/docker-compose.tls.yml (every service on the router's mutual-TLS port 7448).
name: particleformer

x-pf-service: &pf-service
  image: particleformer:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  init: true
  restart: unless-stopped
  depends_on:
    zenoh:
      condition: service_started
  environment: &pf-env
    PF_MODE: client
    PF_CONNECT: '["tcp/zenoh:7447"]'
    PF_CREDENTIALS: /run/pf-credentials
    PF_LOG_LEVEL: INFO
    MUJOCO_GL: egl

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    # written by `pf credentials`: the password dictionary, the access control, this configuration
    command: ["-c", "/zenoh/credentials/zenohd.json5"]
    volumes:
      - ../.pf/credentials/router:/zenoh/credentials:ro
    ports:
      - "127.0.0.1:7447:7447"

  sim:
    <<: *pf-service
    command: ["pf", "sim", "--task", "box_pushing", "--scene", "demo", "--seed", "0",
              "--real-time-factor", "1.0", "--render", "--cam", "zed", "--no-publish-truth"]
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../.pf/credentials/sim.secret:/run/pf-credentials/sim.secret:ro
    healthcheck:  # its liveliness token: declared once it can do its job
      test: ["CMD", "pf", "bus", "alive", "sim", "--identity", "sim", "--wait", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  perception:
    <<: *pf-service
    command: ["pf", "perception", "--scene", "demo", "--source", "sim", "--cam", "zed",
              "--objects", "services/perception/configs/box_pushing.yaml"]
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../.pf/credentials/perception.secret:/run/pf-credentials/perception.secret:ro
    healthcheck:  # its liveliness token: declared once it can do its job
      test: ["CMD", "pf", "bus", "alive", "perception", "--identity", "perception", "--wait", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s
    depends_on:
      zenoh:
        condition: service_started
      sim:
        condition: service_healthy

  bridge-left:
    <<: *pf-service
    command: ["pf", "robot-bridge", "--arm", "left", "--backend", "sim", "--scene", "demo"]
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../.pf/credentials/bridge-left.secret:/run/pf-credentials/bridge-left.secret:ro
    healthcheck:  # its liveliness token: declared once it can do its job
      test: ["CMD", "pf", "bus", "alive", "robot_bridge", "--identity", "bridge-left", "--wait", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s
    depends_on:
      zenoh:
        condition: service_started
      sim:
        condition: service_healthy

  worldmodel:
    <<: *pf-service
    # the model `pf up --task box_pushing` plans with when none is named (services/launcher/system.py default_model)
    command: ["pf", "worldmodel", "--model", "particleformer-cpu=models/box_pushing/particleformer-cpu/model.pt",
              "--torch-threads", "1"]
    deploy:  # `pf up --worldmodel-replicas N`; each replica's instance is its container's hostname-pid, so its own
      replicas: ${PF_WORLDMODEL_REPLICAS:-1}
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../.pf/credentials/worldmodel.secret:/run/pf-credentials/worldmodel.secret:ro
    healthcheck:  # its liveliness token: declared once it can do its job
      test: ["CMD", "pf", "bus", "alive", "worldmodel", "--this-host", "--identity", "worldmodel", "--wait", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  planner:
    <<: *pf-service
    # pf up's planner, but for the snapshot bound: beside the simulator's rendering and perception on a
    # 2-core host shared with other jobs (deploy/compose-smoke.sh), a planning step took 1.3 s (median,
    # load average 8-10) to 4.3-6.6 s (load 14-17), where pf up's 2 s dropped every plan and the box never
    # moved; the arm stands still while the planner thinks, so what it planned still fits the world it sends to
    command: ["pf", "planner", "--scene", "demo", "--model", "particleformer-cpu", "--arm", "left",
              "--http-port", "8700", "--samples", "32", "--iterations", "1", "--horizon", "5",
              "--snapshot-max-age", "8.0", "--rollout-timeout", "10.0", "--workspace-high", "0.6", "0.4", "0.45"]
    volumes:
      - ../models:/app/models:ro
      - ../data:/app/data
      - ../.pf/credentials/planner.secret:/run/pf-credentials/planner.secret:ro
    depends_on:
      zenoh:
        condition: service_started
      worldmodel:
        condition: service_healthy
      bridge-left:
        condition: service_healthy
      perception:
        condition: service_healthy
    environment:
      <<: *pf-env
      # the API listens beyond loopback inside the container, so it requires a token
      PF_HTTP_HOST: 0.0.0.0
      PF_API_TOKEN: ${PF_API_TOKEN:?set PF_API_TOKEN to protect the planner API}
    ports:
      - "127.0.0.1:8700:8700"
    healthcheck:  # ready, not merely alive: its API serves, the world model answers, state and particles are fresh
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8700/readyz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
