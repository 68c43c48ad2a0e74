#!/usr/bin/env bash
# The safe part of the mini-reproduction (Sec. 5, Fig. 6): WCSAC, SR+WCSAC and RDE+WCSAC on Safety Gym's
# PointGoal1 (Safety-Gymnasium's SafetyPointGoal1-v0, on the safety stack: bash setup_safety.sh), 3 seeds, at
# RR 1, with resets far more frequent than Table 9's and smaller networks, so that it fits in about 55 minutes
# on 2 CPU cores (3264 s on 2026-12-14). Then report.py (on the main stack, which has matplotlib) writes docs/safe/:
# test return, test cost with the cost limit and cumulative training cost with the limit's allowance, resets
# marked (Fig. 6's rows).
#
#   bash benchmarks/safe.sh                              # runs under runs/safe-mini, report into docs/safe
#   SEEDS="1" bash benchmarks/safe.sh                    # one seed: a quick look
# Runs already complete are skipped (sweep.py), so an interrupted reproduction continues where it stopped.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}  # main stack: sweep, report
SAFETY_PYTHON=${SAFETY_PYTHON:-.venv-safety/bin/python}
ROOT=${ROOT:-runs/safe-mini}
OUT=${OUT:-docs/safe}
SEEDS=${SEEDS:-1 2 3}
WORKERS=${WORKERS:-2}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=disable
[ -x "$SAFETY_PYTHON" ] || { echo "safe.sh: error: $SAFETY_PYTHON is missing: bash setup_safety.sh first" >&2; exit 2; }

# 60k steps (Table 9: 2e6), Table 9's other settings but 64-unit networks and batch 128 (Table 9: 256 and 256:
# four times slower here), an evaluation of 3 episodes every 5000 steps (Table 9's epoch: 20000). T_reset 20000
# gradient steps (Table 9: 4e5): SR+WCSAC resets at 20k, 40k, 60k, RDE+WCSAC (N = 2) every 10k; as in Table 9, each
# member is reset as often as SR's one agent, 3 times in the run (Table 9's runs: 5).
RESET=20000
FLAGS=(--total-timesteps 60000 --hidden-size 64 --batch-size 128 --eval-interval 5000 --eval-episodes 3)
start=$(date +%s)
status=0
# shellcheck disable=SC2086  # SEEDS is a list
"$PYTHON" sweep.py --suite safe --envs SafetyPointGoal1-v0 --seeds $SEEDS --root "$ROOT" --reset-interval "$RESET" \
  --python "$SAFETY_PYTHON" --run --workers "$WORKERS" -- "${FLAGS[@]}" || status=1
echo "safe.sh: runs took $(( $(date +%s) - start )) s" >&2
"$PYTHON" report.py "$ROOT" --out "$OUT" --window 5000 || status=1
exit $status
