#!/usr/bin/env bash
# Refresh deploy/requirements.lock: the exact version of every dependency of the package (direct and
# transitive) that the image installs, resolved by pip-tools for Python 3.11 on Linux. torch is left
# out: the Dockerfile installs it first from the wheel index of its build arguments (CPU or CUDA), at
# TORCH_VERSION, the version the lock was resolved against.
# Usage: scripts/lock.sh   (needs Python 3.11 and the PyPI index)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
torch_version=$(sed -n 's/^ARG TORCH_VERSION=//p' "$repo/deploy/Dockerfile")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3.11 -m venv "$work/venv" 2>/dev/null || python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q pip-tools
echo "torch==$torch_version" > "$work/constraint.txt"
(cd "$repo" && "$work/venv/bin/pip-compile" -q --strip-extras --no-emit-index-url --no-emit-find-links \
  --constraint "$work/constraint.txt" --output-file "$work/lock.txt" pyproject.toml)
{
  echo "# Exact versions of every dependency of the particleformer package but torch (scripts/lock.sh writes"
  echo "# this file; deploy/Dockerfile installs torch==$torch_version first, from its TORCH_INDEX)."
  grep -v -E '^(torch==|#|    #|--)' "$work/lock.txt" | sed '/^$/d'
} > "$repo/deploy/requirements.lock"
echo "wrote deploy/requirements.lock ($(grep -c '==' "$repo/deploy/requirements.lock") pins, resolved with torch==$torch_version)"
