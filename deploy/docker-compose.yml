# ParticleFormer on Docker: a zenohd router and one container per service.
#   docker compose -f deploy/docker-compose.yml up --build
# The commands are the ones `pf up --task box_pushing` runs locally (tests/launcher checks it);
# transport comes from the environment: client mode, connecting to the router by name.
# Real rig: add -f deploy/docker-compose.rig.yml. CUDA world model: add -f deploy/docker-compose.cuda.yml.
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
  environment:
    PF_MODE: client
    PF_CONNECT: '["tcp/zenoh:7447"]'
    PF_LOG_LEVEL: INFO
    MUJOCO_GL: egl
  volumes:
    - ../models:/app/models:ro
    - ../data:/app/data

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    command: ["-c", "/zenoh/zenohd.json5"]
    volumes:
      - ./zenohd.json5:/zenoh/zenohd.json5:ro
    ports:
      - "7447:7447"
      - "8000:8000"

  sim:
    <<: *pf-service
    command: ["pf", "sim", "--task", "box_pushing", "--scene", "demo", "--seed", "0",
              "--real-time-factor", "1.0", "--render", "--cam", "zed", "--no-publish-truth"]

  perception:
    <<: *pf-service
    command: ["pf", "perception", "--scene", "demo", "--source", "sim", "--cam", "zed",
              "--objects", "services/perception/configs/box_pushing.yaml"]

  bridge-left:
    <<: *pf-service
    command: ["pf", "robot-bridge", "--arm", "left", "--backend", "sim", "--scene", "demo"]

  worldmodel:
    <<: *pf-service
    command: ["pf", "worldmodel", "--model", "particleformer=models/box_pushing/particleformer/model.pt",
              "--torch-threads", "1"]

  planner:
    <<: *pf-service
    command: ["pf", "planner", "--scene", "demo", "--model", "particleformer", "--arm", "left",
              "--http-port", "8700", "--samples", "32", "--iterations", "1", "--horizon", "5",
              "--snapshot-max-age", "5.0", "--rollout-timeout", "10.0"]
    environment:
      PF_MODE: client
      PF_CONNECT: '["tcp/zenoh:7447"]'
      PF_LOG_LEVEL: INFO
      # the API listens beyond loopback inside the container, so it requires a token
      PF_HTTP_HOST: 0.0.0.0
      PF_API_TOKEN: ${PF_API_TOKEN:?set PF_API_TOKEN to protect the planner API}
    ports:
      - "8700:8700"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8700/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
