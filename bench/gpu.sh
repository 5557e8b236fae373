#!/usr/bin/env bash
# The GPU path in one prepared script (issue 43): paper-preset training throughput, the planner at
# B=1024, H=10, N=300, and the box_pushing closed loop with 10x the CPU budget's samples.
#
#   bench/gpu.sh [--device cuda] [--ci] [--out DIR] [--data DIR]
#
# --ci runs every part end to end at CI size (a 2-episode dataset, 2 training steps of batch 4 per
# epoch of the cpu-small network, the planner at 16x3x50, one closed-loop goal of 2 steps); with --device cpu it is what
# tests/test_gpu_script.py runs. Without --ci: 20 episodes of data (unless --data), 2 paper-preset
# epochs of 50 steps at batch 64, the planner at 1024x10x300 (5 steps), 10 goals (seeds 100-109) of
# at most 30 steps at 320 samples x 1 iteration x horizon 5. Every figure is printed with the device
# that gave it; run with PYTHONPATH=. from the repository root (the device machine's working copy).
set -euo pipefail

DEVICE=cuda
CI=0
OUT=""
DATA=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --ci) CI=1; shift ;;
    --out) OUT="$2"; shift 2 ;;
    --data) DATA="$2"; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
PY="${PYTHON:-python}"
OUT="${OUT:-$(mktemp -d -t pf-gpu-XXXXXX)}"
mkdir -p "$OUT"
export MUJOCO_GL="${MUJOCO_GL:-egl}"

if [[ $CI == 1 ]]; then  # the same path at toy size: the cpu-small network, one thread
  PRESET=cpu-small; THREADS=1; EPISODES=2; FRAMES=8; EPOCHS=2; STEPS=2; BATCH=4; PLAN=16x3x50; PLAN_STEPS=1
  GOALS=1; MAX_STEPS=2; SAMPLES=32
else
  PRESET=paper; THREADS=2; EPISODES=20; FRAMES=30; EPOCHS=2; STEPS=50; BATCH=64; PLAN=1024x10x300; PLAN_STEPS=5
  GOALS=10; MAX_STEPS=30; SAMPLES=320
fi
"$PY" - "$DEVICE" <<'EOF'
import sys, torch
dev = sys.argv[1]
name = torch.cuda.get_device_name(0) if dev.startswith("cuda") and torch.cuda.is_available() else "the CPU"
if dev.startswith("cuda") and not torch.cuda.is_available():
    sys.exit(f"gpu.sh: --device {dev} but torch sees no CUDA device (use --device cpu for the CPU form)")
print(f"gpu.sh: device {dev} ({name}), torch {torch.__version__}")
EOF

echo "== 1. $PRESET-preset training throughput (box_pushing, $EPOCHS epochs x $STEPS steps, batch $BATCH)"
if [[ -z "$DATA" ]]; then
  DATA="$OUT/data"
  [[ -f "$DATA/manifest.json" ]] || "$PY" -m services.cli datagen --task box_pushing --episodes "$EPISODES" \
    --frames "$FRAMES" --seed 0 --out "$DATA" --workers 2 > "$OUT/datagen.log" 2>&1
fi
"$PY" -m services.cli train --task box_pushing --data "$DATA" --model particleformer --preset "$PRESET" \
  --epochs "$EPOCHS" --steps-per-epoch "$STEPS" --batch-size "$BATCH" --device "$DEVICE" --threads "$THREADS" \
  --out "$OUT/train" \
  > "$OUT/train.log" 2>&1
"$PY" - "$OUT/train/log.jsonl" "$STEPS" "$BATCH" "$DEVICE" "$PRESET" <<'EOF'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
steps, batch = int(sys.argv[2]), int(sys.argv[3])
last = rows[-1]["elapsed_s"] - rows[-2]["elapsed_s"]  # the last epoch: warm, its validation included
print(f"training: {steps * batch / last:.1f} windows/s ({sys.argv[5]} preset, batch {batch}, k = 5, last epoch "
      f"{last:.1f} s with its validation) on {sys.argv[4]}")
EOF

echo "== 2. planner at $PLAN"
"$PY" bench/planner.py --device "$DEVICE" --skip-toy --skip-rates --settings "$PLAN" --steps "$PLAN_STEPS" \
  --threads 2 2>&1 | grep -v '^\s*$' | tail -n 12

echo "== 3. box_pushing closed loop, $GOALS goal(s) from seed 100, $SAMPLES samples x 1 iteration x horizon 5"
"$PY" bench/closed_loop.py --task box_pushing --goals "$GOALS" --first-seed 100 --models particleformer-cpu --truth \
  --max-steps "$MAX_STEPS" --device "$DEVICE" --per-goal \
  --planner-flags "--samples $SAMPLES --iterations 1 --horizon 5" 2>&1 | grep -v '^\s*$' | tail -n $((GOALS + 6))
echo "gpu.sh: done ($OUT)"
