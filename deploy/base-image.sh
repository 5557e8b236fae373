#!/usr/bin/env bash
# Build the image's base (Debian bookworm, Python 3.11, pip) from Debian's mirror, for a Docker host
# that reaches Debian's packages but no image registry. A normal host skips this: the Dockerfile's
# default base is python:3.11-slim-bookworm.
#   deploy/base-image.sh [IMAGE]          # default particleformer-base:bookworm; kept if it exists
#   docker compose ... build --build-arg BASE_IMAGE=particleformer-base:bookworm
# Environment: PF_DEBIAN_MIRROR (default http://deb.debian.org/debian), PF_REBUILD_BASE=1 to rebuild.
# Certificate authorities added to this host (/usr/local/share/ca-certificates, e.g. those of a
# TLS-inspecting proxy) are trusted in the image too, so pip reaches PyPI from it as from the host.
set -euo pipefail

usage() { sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; }
case "${1:-}" in -h|--help) usage; exit 0 ;; esac

IMAGE=${1:-particleformer-base:bookworm}
MIRROR=${PF_DEBIAN_MIRROR:-http://deb.debian.org/debian}

if [ "${PF_REBUILD_BASE:-0}" != 1 ] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
  echo "base image $IMAGE exists (PF_REBUILD_BASE=1 rebuilds it)"
  exit 0
fi
[ "$(id -u)" = 0 ] || { echo "error: debootstrap needs root" >&2; exit 1; }
command -v debootstrap >/dev/null || {
  echo "installing debootstrap"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap
}

root=$(mktemp -d /var/tmp/pf-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "debootstrap bookworm from $MIRROR into $root"
debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,python-is-python3,ca-certificates \
  bookworm "$root" "$MIRROR" >"$root.log" 2>&1 || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"

cat >"$root/etc/apt/sources.list" <<SOURCES
deb $MIRROR bookworm main
deb $MIRROR bookworm-updates main
deb ${MIRROR%/debian}/debian-security bookworm-security main
SOURCES
shopt -s nullglob
extra_cas=(/usr/local/share/ca-certificates/*.crt)
if [ ${#extra_cas[@]} -gt 0 ]; then
  echo "trusting this host's added certificate authorities: ${extra_cas[*]##*/}"
  cp "${extra_cas[@]}" "$root/usr/local/share/ca-certificates/"
  out=$(chroot "$root" update-ca-certificates 2>&1) || { echo "$out" >&2; exit 1; }  # quiet when it works
fi
# an image's Python is the image's own, as in python:3.11-slim: pip installs into it (PEP 668)
rm -f "$root"/usr/lib/python3*/EXTERNALLY-MANAGED
chroot "$root" apt-get clean
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/tmp/* "$root"/var/log/*.log

echo "importing $IMAGE"
tar -C "$root" --numeric-owner -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
  --change 'CMD ["python3"]' - "$IMAGE" >/dev/null
docker run --rm "$IMAGE" sh -c 'python --version && pip --version'
