# For a Docker host without an image registry (deploy/compose-smoke.sh adds this file when
# eclipse/zenoh cannot be pulled): the router is the project's own `pf bus router`, from the
# project's image, with the same logins, access control, TLS and published port as zenohd.
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.standin.yml up -d
services:
  zenoh:
    image: particleformer:latest
    # tls/: mutual TLS with router/tls/ (deploy/docker-compose.tls.yml publishes it), as zenohd.json5 listens
    command: ["pf", "bus", "router", "--listen", "tcp/0.0.0.0:7447", "tls/0.0.0.0:7448", "--credentials", "/run/pf-credentials"]
    volumes:  # added to zenohd's mount of the same folder: `pf bus router --credentials DIR` reads
      # DIR/router/passwords.txt and DIR/router/acl.json5, as `pf credentials` lays them out
      - ../.pf/credentials/router:/run/pf-credentials/router:ro
