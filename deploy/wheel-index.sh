#!/usr/bin/env bash
# Make a local wheel index (PEP 503 "simple" layout) holding torch and its dependencies, for an image
# build on a host that cannot reach the PyTorch index. Serve it to the build, e.g.
#   deploy/wheel-index.sh /var/tmp/pf-wheels /opt/wheels
#   python3 -m http.server --bind 127.0.0.1 8765 --directory /var/tmp/pf-wheels &
#   docker build --network host --build-arg TORCH_INDEX=http://127.0.0.1:8765/ -f deploy/Dockerfile .
# Usage: deploy/wheel-index.sh OUT [WHEEL_DIR]
#   OUT        folder to (re)write: OUT/<project>/<wheel> for every wheel
#   WHEEL_DIR  a folder holding the torch wheel (torch-<TORCH_VERSION>+cpu-cp311-...whl); its
#              dependencies come from the host's own pip index (PyPI). Default: /opt/wheels.
# TORCH_VERSION: the Dockerfile's (override with PF_TORCH_VERSION).
set -euo pipefail
case "${1:-}" in -h|--help|"") sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; [ -n "${1:-}" ]; exit ;; esac

repo="$(cd "$(dirname "$0")/.." && pwd)"
out=$1
wheels=${2:-/opt/wheels}
version=${PF_TORCH_VERSION:-$(sed -n 's/^ARG TORCH_VERSION=//p' "$repo/deploy/Dockerfile")}
python=${PYTHON:-python3}
"$python" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || {
  echo "error: $python is not Python 3.11, the image's: its pip would pick wheels for another Python" >&2; exit 1; }
ls "$wheels"/torch-"$version"*.whl >/dev/null 2>&1 || {
  echo "error: no torch-$version wheel in $wheels" >&2; exit 1; }

flat=$(mktemp -d)
trap 'rm -rf "$flat"' EXIT
# torch from WHEEL_DIR (the CPU build: its local version +cpu sorts above PyPI's), the rest from the index
"$python" -m pip download --quiet --only-binary=:all: --dest "$flat" --find-links "$wheels" "torch==$version" \
  2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
torch_file=$(cd "$flat" && ls torch-*.whl)
case "$torch_file" in *+cpu*) ;; *) echo "error: pip chose $torch_file, not the CPU build from $wheels" >&2; exit 1 ;; esac

rm -rf "$out"
for wheel in "$flat"/*.whl; do
  file=${wheel##*/}
  # PEP 503: the project's name, lower case, runs of -_. as one -
  project=$(echo "${file%%-*}" | tr 'A-Z' 'a-z' | sed -E 's/[-_.]+/-/g')
  mkdir -p "$out/$project"
  mv "$wheel" "$out/$project/"
done
echo "wheel index in $out: $(ls "$out" | tr '\n' ' ')"
