#!/usr/bin/env bash
# make compose-smoke: the Compose deployment, built and run for real, checked from the host, stopped.
#   1. a Docker engine and a Compose v2 client (deploy/docker-host.sh gets both on bare Debian);
#   2. the image particleformer:latest built from deploy/Dockerfile, timed. Without an image
#      registry the base is made with debootstrap (deploy/base-image.sh); without the PyTorch
#      index torch comes from a local wheel index (deploy/wheel-index.sh) served on loopback
#      to the build; without eclipse/zenoh the router is `pf bus router` from the project's image
#      (deploy/docker-compose.standin.yml);
#   3. `docker compose up -d`, then the services' own health checks until each is healthy (the
#      time of each is printed; no fixed sleeps);
#   4. deploy/smoke_check.py on the host: /readyz at once, a goal refused without the token and
#      accepted with it, particles received through the router's published port, commands sent
#      by the planner and applied by the bridge, the box moved;
#   5. `docker compose down` while the planner plans: every container must exit 0, promptly.
# Usage: deploy/compose-smoke.sh [--keep]   (--keep: leave the system up, skip step 5)
# Environment: PF_API_TOKEN (default: a random one), PF_SMOKE_OUT (default runs/compose-smoke),
#   PF_BASE_IMAGE / PF_TORCH_INDEX (build arguments; default: chosen as above), PF_TORCH_WHEELS
#   (folder with the torch wheel for a local index, default /opt/wheels; PF_WHEEL_INDEX_PORT, its
#   port on loopback, default 47391), PF_SMOKE_BUDGET (seconds from the goal to a moved box, default
#   110), PF_SMOKE_HEALTHY_TIMEOUT (default 600).
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;; esac
keep=0; [ "${1:-}" = --keep ] && keep=1

repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
out=${PF_SMOKE_OUT:-runs/compose-smoke}
mkdir -p "$out"
py=${PF_PYTHON:-.venv/bin/python}
pf=${PF_PF:-.venv/bin/pf}
[ -x "$py" ] || { echo "error: no $py: run make setup first" >&2; exit 1; }
export PF_API_TOKEN=${PF_API_TOKEN:-$("$py" -c 'import secrets; print(secrets.token_urlsafe(24))')}
project=pf-smoke
image=particleformer:latest
files=(-f deploy/docker-compose.yml)
say() { echo "compose-smoke: $*"; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
  if [ $keep = 0 ] && [ -n "${compose_up:-}" ] && [ -z "${compose_down:-}" ]; then
    say "stopping what was started (docker compose down)"
    docker compose -p $project "${files[@]}" down --timeout 10 >/dev/null 2>&1 || true
  fi
}
trap cleanup EXIT

# --- 1. engine and Compose v2 ------------------------------------------------------------------
deploy/docker-host.sh | sed 's/^/compose-smoke: /'
for port in 7447 8700; do
  if "$py" -c "import socket,sys; s=socket.socket(); sys.exit(s.connect_ex(('127.0.0.1', $port)) != 0)"; then
    echo "error: 127.0.0.1:$port is in use (a running system?); the compose file publishes it" >&2; exit 1
  fi
done

# --- 2. the image ------------------------------------------------------------------------------
pullable() { docker image inspect "$1" >/dev/null 2>&1 || timeout 120 docker pull -q "$1" >/dev/null 2>&1; }
build_args=()
network=()
base=${PF_BASE_IMAGE:-}
if [ -z "$base" ]; then
  if pullable python:3.11-slim-bookworm; then base=python:3.11-slim-bookworm
  else
    say "no image registry: making the base image with debootstrap (deploy/base-image.sh)"
    t=$(now); deploy/base-image.sh particleformer-base:bookworm 2>&1 | sed 's/^/compose-smoke:   /'
    base=particleformer-base:bookworm; say "base image ready in $(since "$t") s"
  fi
fi
build_args+=(--build-arg "BASE_IMAGE=$base")
torch_index=${PF_TORCH_INDEX:-}
if [ -z "$torch_index" ]; then
  default_index=$(sed -n 's/^ARG TORCH_INDEX=//p' deploy/Dockerfile)
  if timeout 20 "$py" -c "import urllib.request; urllib.request.urlopen('$default_index/torch/', timeout=15)" 2>/dev/null; then
    torch_index=$default_index
  else
    say "no PyTorch index: a local wheel index from ${PF_TORCH_WHEELS:-/opt/wheels} (deploy/wheel-index.sh)"
    deploy/wheel-index.sh "$out/wheels" "${PF_TORCH_WHEELS:-/opt/wheels}" | sed 's/^/compose-smoke:   /'
    # a fixed port keeps the build argument, and so the build cache of every layer from torch on, the same
    port=${PF_WHEEL_INDEX_PORT:-47391}
    if "$py" -c "import socket,sys; sys.exit(socket.socket().connect_ex(('127.0.0.1', $port)) != 0)"; then
      port=$("$py" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    fi
    "$py" -m http.server --bind 127.0.0.1 "$port" --directory "$out/wheels" >"$out/wheel-index.log" 2>&1 &
    pids+=($!)
    torch_index=http://127.0.0.1:$port/
    network=(--network host)  # the build reaches the index on this host's loopback
    for _ in $(seq 50); do "$py" -c "import urllib.request; urllib.request.urlopen('${torch_index}torch/')" 2>/dev/null && break; sleep 0.1; done
  fi
fi
build_args+=(--build-arg "TORCH_INDEX=$torch_index")
say "building $image (base $base, torch from $torch_index); log $out/build.log"
t_build=$(now)
if ! docker build "${network[@]}" "${build_args[@]}" -t "$image" \
    -f deploy/Dockerfile . >"$out/build.log" 2>&1; then
  tail -30 "$out/build.log" >&2; echo "error: the image did not build; see $out/build.log" >&2; exit 1
fi
build_s=$(since "$t_build")
image_size=$(docker image inspect -f '{{.Size}}' "$image" | awk '{ printf "%.2f GB", $1 / 1e9 }')
say "image built in $build_s s ($image_size)"
# the image installs exactly the lock's versions, so two builds resolve the same ones
docker run --rm --network none "$image" pip freeze --all >"$out/freeze.txt" 2>"$out/freeze.err" \
  || { cat "$out/freeze.err" >&2; echo "error: cannot list the image's packages" >&2; exit 1; }
lock_line=$("$py" - deploy/requirements.lock "$out/freeze.txt" <<'EOF_LOCK'
import re, sys
def name(n): return re.sub(r"[-_.]+", "-", n).strip().lower()
def pins(path):
    out = {}
    for line in open(path):
        line = line.split("#")[0].split(";")[0].strip()
        if "==" in line and not line.startswith("-"):
            n, v = line.split("==", 1)
            out[name(n)] = v.strip()
    return out
lock, image = pins(sys.argv[1]), pins(sys.argv[2])
wrong = [f"{n} {v} (image: {image.get(n, 'missing')})" for n, v in sorted(lock.items()) if image.get(n) != v]
if wrong:
    print("error: the image does not hold the lock's versions: " + ", ".join(wrong))
    sys.exit(1)
print(f"{len(lock)} of {len(lock)} pins of deploy/requirements.lock installed at their versions "
      f"({len(image)} packages in the image)")
EOF_LOCK
) || { echo "$lock_line" >&2; exit 1; }
say "lock: $lock_line"
for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done; pids=()

router=$(sed -n 's/^    image: \(eclipse\/zenoh:.*\)$/\1/p' deploy/docker-compose.yml)
if ! pullable "$router"; then
  say "no $router image: the router is \`pf bus router\` from $image (deploy/docker-compose.standin.yml)"
  files+=(-f deploy/docker-compose.standin.yml)
fi

# --- 3. up, and each service's health ----------------------------------------------------------
"$pf" credentials --out .pf/credentials >/dev/null
services=$(docker compose -p $project "${files[@]}" config --services | tr '\n' ' ')
say "docker compose up -d: $services"
t_up=$(now)
compose_up=1
docker compose -p $project "${files[@]}" up -d --no-build >"$out/up.log" 2>&1 &
up_pid=$!
declare -A healthy_at
deadline=$(( $(date +%s) + ${PF_SMOKE_HEALTHY_TIMEOUT:-600} ))
while :; do
  pending=0
  declare -A seen=()
  while read -r service name state health; do
    [ -n "$name" ] || continue
    seen[$service]=1
    if [ "$state" = exited ] || [ "$state" = dead ] || [ "$health" = unhealthy ]; then
      echo "error: $name is $state${health:+ ($health)}" >&2
      docker compose -p $project "${files[@]}" logs --no-color --tail 40 "$service" >&2; exit 1
    fi
    if [ -z "${healthy_at[$name]:-}" ] && { [ "$health" = healthy ] || { [ -z "$health" ] && [ "$state" = running ]; }; }; then
      healthy_at[$name]=$(since "$t_up")
      say "  +${healthy_at[$name]} s  $name ${health:-running (no health check)}"
    fi
    [ -n "${healthy_at[$name]:-}" ] || pending=1
  done < <(docker compose -p $project "${files[@]}" ps -a --format '{{.Service}} {{.Name}} {{.State}} {{.Health}}' 2>/dev/null)
  for s in $services; do [ -n "${seen[$s]:-}" ] || pending=1; done
  [ $pending = 0 ] && break
  [ "$(date +%s)" -lt "$deadline" ] || { echo "error: not all healthy in ${PF_SMOKE_HEALTHY_TIMEOUT:-600} s" >&2; exit 1; }
  sleep 1
done
wait $up_pid || { cat "$out/up.log" >&2; exit 1; }
# every service's log from its start, and on until it exits (the shutdown lines included)
docker compose -p $project "${files[@]}" logs -f --no-color >"$out/services.log" 2>&1 &
logs_pid=$!
pids+=($logs_pid)
healthy_s=$(since "$t_up")
say "all healthy $healthy_s s after up"

# --- 4. from the host --------------------------------------------------------------------------
set +e
"$py" deploy/smoke_check.py --token "$PF_API_TOKEN" --credentials .pf/credentials \
  --budget "${PF_SMOKE_BUDGET:-110}" 2>&1 | tee "$out/check.log"
check_rc=${PIPESTATUS[0]}
set -e
[ $keep = 1 ] && { say "left running (--keep): docker compose -p $project ${files[*]} down"; exit $check_rc; }

# --- 5. down while the planner plans: every container exits 0 -----------------------------------
containers=$(docker compose -p $project "${files[@]}" ps -a --format '{{.Name}}' | tr '\n' ' ')
docker events --since "$(date +%s)" --filter type=container --filter label=com.docker.compose.project=$project \
  --format '{{.TimeNano}} {{.Action}} {{.Actor.Attributes.name}} {{index .Actor.Attributes "exitCode"}}' \
  >"$out/events.log" 2>&1 &
events_pid=$!
pids+=($events_pid)
sleep 1  # the events stream is attached
planner_state=$(curl -sf --max-time 3 http://127.0.0.1:8700/status | "$py" -c 'import json,sys; print(json.load(sys.stdin)["state"])' || echo unknown)
say "docker compose down (the planner is $planner_state)"
t_down=$(now)
docker compose -p $project "${files[@]}" down --timeout 10 >"$out/down.log" 2>&1
compose_down=1
down_s=$(since "$t_down")
sleep 1
kill $events_pid 2>/dev/null || true
wait $logs_pid 2>/dev/null || true
bad_exit=0
exits=""
for c in $containers; do
  # die: the exit code; stop time: from the first kill (SIGTERM) to the die of that container
  read -r code stop_s < <(awk -v c="$c" '$3 == c && $2 == "kill" && !k { k = $1 }
    $3 == c && $2 == "die" { printf "%s %.2f\n", $4, (k ? ($1 - k) / 1e9 : 0); exit }' "$out/events.log")
  exits+="${c#$project-}=${code:-?} (${stop_s:-?} s) "
  [ "${code:-}" = 0 ] || bad_exit=1
done
say "down in $down_s s; exit code (SIGTERM to exit) of each container: $exits"
sigterm_lines=$(grep -c "stopping on SIGTERM" "$out/services.log" || true)

# --- summary -----------------------------------------------------------------------------------
summary=$(grep '^smoke: {' "$out/check.log" | tail -1 | sed 's/^smoke: //')
"$py" - "$summary" "$build_s" "$image_size" "$healthy_s" "$down_s" "$exits" "$bad_exit" "$check_rc" "$sigterm_lines" \
  "$planner_state" <<'EOF'
import json, sys
summary, build_s, size, healthy_s, down_s, exits, bad_exit, check_rc, sigterm, planner_state = sys.argv[1:]
r = json.loads(summary) if summary else {}
print("compose-smoke: summary")
print(f"  build            {build_s} s, image {size}")
print(f"  healthy          every service {healthy_s} s after up (each above)")
print(f"  /readyz          {r.get('readyz_at_healthy')} right after healthy; goal without token {r.get('goal_without_token')}, "
      f"with token {r.get('goal_with_token')}; requests sent again after a cut connection: {len(r.get('http_retries', []))}")
print(f"  particles        {r.get('particles_received')} received on the host ({r.get('particles_rate_hz')} Hz)")
latency = r.get("step_latency_s")
print(f"  commands         {r.get('commands_sent')} sent by the planner, {r.get('commands_applied')} applied by the bridge; "
      f"step latency {'-' if latency is None else f'{latency:.2f}'} s (median); plans dropped as stale "
      f"{r.get('planner_counters', {}).get('stale_plan_dropped', 0)}")
print(f"  box              moved {100 * (r.get('box_moved_m') or 0):.1f} cm along the push in {r.get('time_to_move_s')} s")
print(f"  down             while the planner was {planner_state}: {down_s} s; {exits.strip()}; "
      f"'stopping on SIGTERM' logged {sigterm} times")
ok = check_rc == "0" and bad_exit == "0"
print(f"compose-smoke: {'PASSED' if ok else 'FAILED'}" + ("" if ok else ": " + "; ".join(
    r.get("failed", []) + (["a container did not exit 0"] if bad_exit != "0" else []))))
sys.exit(0 if ok else 1)
EOF
