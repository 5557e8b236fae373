#!/usr/bin/env bash
# Closed-loop outcomes of the previous planning path and the faster one (issue 43), on the goal seeds
# 100-109 of the three tasks, one command per row; run it on a quiet machine (the outcome does not
# depend on load, the plan s/step column does).
#
#   bench/closed_loop_speed.sh [K] [GOALS]      (K: --plan-particles, default 64; GOALS default 10)
#
# Per task: the launcher's planner flags as they are (the previous path; the contact gate now decides
# before the rollout, which gives the same clouds), then the same with --plan-particles K; rope_sweeping
# also with the saved time spent on twice the samples (--samples 128).
set -euo pipefail
K="${1:-64}"
GOALS="${2:-10}"
PY="${PYTHON:-python}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
for task in box_pushing cloth_gathering rope_sweeping; do
  base=$("$PY" -c "from services.launcher.system import task_planner_flags as f; print(' '.join(f('$task')))")
  variants=("$base" "$base --plan-particles $K")
  [[ $task == rope_sweeping ]] && variants+=("$base --plan-particles $K --samples 128")
  for flags in "${variants[@]}"; do
    echo "== $task: $flags"
    "$PY" bench/closed_loop.py --task "$task" --goals "$GOALS" --first-seed 100 --models particleformer-cpu --truth \
      --per-goal --planner-flags "$flags"
  done
done
