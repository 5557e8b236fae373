#!/usr/bin/env bash
# Give this host what deploy/compose-smoke.sh needs: a running Docker engine and a Compose v2 client.
# A normal Docker host has both and this does nothing. On a bare Debian machine (root, apt), it
#   1. installs Debian's docker.io (the engine) when dockerd is missing, and starts dockerd in the
#      background with its default flags, logging to /var/log/dockerd.log (no systemd needed);
#   2. when `docker compose` is missing, installs Compose v2 from Debian: bookworm's docker-compose
#      is the old Python v1, so the docker-compose package of Debian 13 (trixie; a Go build of
#      Compose v2 that installs the CLI plugin /usr/libexec/docker/cli-plugins/docker-compose) is
#      taken with apt pinning: trixie's packages get priority 1, so nothing else is upgraded from it.
# Usage: deploy/docker-host.sh [--check]    (--check: only say what is missing; exit 1 if anything)
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;; esac
check_only=0; [ "${1:-}" = --check ] && check_only=1

engine_up() { docker info >/dev/null 2>&1; }
compose_v2() { docker compose version >/dev/null 2>&1; }

if engine_up && compose_v2; then
  echo "docker host: engine $(docker version -f '{{.Server.Version}}'), $(docker compose version)"
  exit 0
fi
if [ $check_only = 1 ]; then
  engine_up || echo "docker host: no Docker engine answers (docker info)"
  compose_v2 || echo "docker host: no Compose v2 client (docker compose version)"
  exit 1
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  echo "error: no Docker engine or no Compose v2 client, and this is not a Debian host as root: install" >&2
  echo "Docker Engine and the Compose plugin (https://docs.docker.com/engine/install/)" >&2
  exit 1
fi

apt_updated=0
apt_install() {
  [ $apt_updated = 1 ] || { apt-get update -qq; apt_updated=1; }
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

if ! engine_up; then
  if ! command -v dockerd >/dev/null; then
    echo "docker host: installing Debian's docker.io"
    apt_install docker.io
  fi
  command -v docker >/dev/null || apt_install docker.io
  if ! pgrep -x dockerd >/dev/null; then
    echo "docker host: starting dockerd (log /var/log/dockerd.log)"
    nohup dockerd >>/var/log/dockerd.log 2>&1 &
  fi
  for _ in $(seq 60); do engine_up && break; sleep 1; done
  engine_up || { echo "error: dockerd did not answer in 60 s; see /var/log/dockerd.log" >&2; tail -5 /var/log/dockerd.log >&2; exit 1; }
fi

if ! compose_v2; then
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  if [ "$codename" = bookworm ]; then
    echo "docker host: installing Compose v2 (docker-compose from Debian trixie, pinned to priority 1)"
    cat >/etc/apt/sources.list.d/pf-trixie.sources <<SOURCES
Types: deb
URIs: http://deb.debian.org/debian
Suites: trixie
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SOURCES
    printf 'Package: *\nPin: release n=trixie\nPin-Priority: 1\n' >/etc/apt/preferences.d/pf-trixie
    apt_updated=0
    apt_install -t trixie docker-compose
  else  # trixie and later: Debian's own docker-compose is Compose v2
    apt_install docker-compose
  fi
  compose_v2 || { echo "error: docker compose still missing after installing docker-compose" >&2; exit 1; }
fi
echo "docker host: engine $(docker version -f '{{.Server.Version}}'), $(docker compose version)"
