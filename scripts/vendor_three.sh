#!/usr/bin/env bash
# Vendor three.js from the npm registry into the planner's static folder (see its README.md).
# Usage: scripts/vendor_three.sh [VERSION]   (default 0.170.0)
set -euo pipefail
version=${1:-0.170.0}
dest="$(cd "$(dirname "$0")/.." && pwd)/services/planner/static/vendor/three"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
meta=$(curl -fsS "https://registry.npmjs.org/three/$version")
tarball=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["dist"]["tarball"])' "$meta")
integrity=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["dist"]["integrity"])' "$meta")
curl -fsS -o "$work/three.tgz" "$tarball"
got="sha512-$(openssl dgst -sha512 -binary "$work/three.tgz" | base64 -w0)"
[ "$got" = "$integrity" ] || { echo "integrity mismatch: $got != $integrity" >&2; exit 1; }
tar xzf "$work/three.tgz" -C "$work"
cp "$work/package/build/three.module.min.js" "$work/package/examples/jsm/controls/OrbitControls.js" \
   "$work/package/LICENSE" "$dest/"
echo "three@$version, npm integrity $integrity"
(cd "$dest" && sha256sum three.module.min.js OrbitControls.js)
