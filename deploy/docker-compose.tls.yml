# The bus across hosts: every service reaches the router over mutual TLS (tls/, port 7448), not tcp/.
#   .venv/bin/pf credentials --out .pf/credentials --router-name ROUTER_HOST   # logins, a CA, one certificate each
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tls.yml up --build
# (add -f deploy/docker-compose.rig.yml before this file for a real rig). The router's configuration, written
# by `pf credentials`, listens on tcp/ (the host's loopback, as before) and on tls/0.0.0.0:7448, where it
# requires a client certificate of the bus's CA before any login (services/common/tls.py). This file
# publishes 7448 on every interface, so that a service on another host (a GPU host's world model) connects
# with PF_CONNECT='["tls/ROUTER_HOST:7448"]' and its own tls/<identity> folder; ROUTER_HOST must be a name in
# the router's certificate (--router-name). Each container mounts only its identity's certificate, key and
# the CA's certificate, never the CA's key.
services:
  zenoh:
    ports:
      - "7448:7448"

  sim:
    environment:
      PF_CONNECT: '["tls/${PF_ROUTER_HOST:-zenoh}:7448"]'
    volumes:
      - ../.pf/credentials/tls/sim:/run/pf-credentials/tls/sim:ro

  perception:
    environment:
      PF_CONNECT: '["tls/${PF_ROUTER_HOST:-zenoh}:7448"]'
    volumes:
      - ../.pf/credentials/tls/perception:/run/pf-credentials/tls/perception:ro

  bridge-left:
    environment:
      PF_CONNECT: '["tls/${PF_ROUTER_HOST:-zenoh}:7448"]'
    volumes:
      - ../.pf/credentials/tls/bridge-left:/run/pf-credentials/tls/bridge-left:ro

  worldmodel:
    environment:
      PF_CONNECT: '["tls/${PF_ROUTER_HOST:-zenoh}:7448"]'
    volumes:
      - ../.pf/credentials/tls/worldmodel:/run/pf-credentials/tls/worldmodel:ro

  planner:
    environment:
      PF_CONNECT: '["tls/${PF_ROUTER_HOST:-zenoh}:7448"]'
    volumes:
      - ../.pf/credentials/tls/planner:/run/pf-credentials/tls/planner:ro
