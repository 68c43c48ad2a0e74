#!/usr/bin/env bash
# The mini-reproduction of the paper's collapse claim (Sec. 4.2-4.3, Fig. 3, Fig. 4b) on 2 CPU cores, in about 20
# minutes (docs/reproduce.md gives the measured times): X, SR+X and RDE+X, 3 seeds each, SR+X reset 3 times and RDE+X
# 6 or 7 times per run, on the tasks below. Then report.py writes its figures and tables to docs/collapse.
#   bash benchmarks/collapse.sh                          # everything (run folders under runs/collapse)
#   PARTS=sac SEEDS="1" bash benchmarks/collapse.sh      # one part, one seed: a quick check
# Runs already complete are skipped (sweep.py), so an interrupted reproduction continues where it stopped.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}  # the main stack's
ROOT=${ROOT:-runs/collapse}
OUT=${OUT:-docs/collapse}
SEEDS=${SEEDS:-1 2 3}
WORKERS=${WORKERS:-2}
PARTS=${PARTS:-sac cartpole minigrid}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # one thread per run: WORKERS runs share the cores

# Every flag used below must exist in the script that receives it: fail here, not an hour in.
need() {  # need SCRIPT FLAG...
  local script=$1 help missing=""
  shift
  help=$("$PYTHON" "$script" --help 2>&1) || { echo "collapse.sh: $script --help failed: $help" >&2; exit 2; }
  for flag in "$@"; do
    [[ $flag == --* ]] && ! grep -q -- "$flag\b" <<<"$help" && missing="$missing $flag"
  done
  [ -z "$missing" ] || { echo "collapse.sh: $script has no$missing" >&2; exit 2; }
}

# T_reset is counted in gradient steps of one member: SR+X is reset every T_reset env steps (RR 1) and RDE+X
# every T_reset / 2, so that at each of RDE's resets the other member has trained for T_reset / 2 steps.
# SAC on Pendulum-v1: 20k steps at RR 1; SR resets at 6k, 12k, 18k; RDE every 3k. lr 1e-3: with 3e-4 a
# fresh member needed about 5k steps to relearn, so RDE's other member was still poor at each reset.
SAC_RESET=6000
SAC=(--total-timesteps 20000 --learning-starts 1000 --hidden-size 64 --batch-size 128 --lr 1e-3
     --eval-interval 1000 --eval-episodes 3)
# DQN on CartPole-v1 (rde_dqn.py's quick-run defaults otherwise; lr 1e-3 and batch 64 to relearn within a reset
# interval): 30k steps at RR 1, epsilon 1 -> 0.05 over the first 8k; SR resets at 8k, 16k, 24k; RDE every 4k.
CARTPOLE_RESET=8000
CARTPOLE=(--total-timesteps 30000 --lr 1e-3 --batch-size 64 --exploration-steps 8000 --eval-interval 1000
          --eval-episodes 3)
# DQN on MiniGrid-Empty-5x5-v0: 30k steps at RR 1, epsilon 0.9 -> 0.05 over the first 8k, a smaller and
# faster-learning network than Table 8's, the paper's reward scale (R_1 = 10, rde_dqn.py's default on MiniGrid);
# SR resets at 8k, 16k, 24k; RDE every 4k. gamma 0.9, not Table 8's 0.99: at 0.99 DQN solves the room and then loses
# it by itself in every seed, which leaves no policy for a reset to lose (docs/rde_dqn.md says why).
MINIGRID_RESET=8000
MINIGRID=(--total-timesteps 30000 --learning-starts 1000 --hidden-size 64 --batch-size 64 --lr 5e-4
          --exploration-steps 8000 --target-update-interval 500 --eval-interval 1000 --eval-episodes 10 --gamma 0.9)

status=0
sweep() {  # sweep SUITE ENV RESET_INTERVAL FLAGS...
  local suite=$1 env=$2 reset=$3
  shift 3
  # shellcheck disable=SC2086  # SEEDS is a list
  "$PYTHON" sweep.py --suite "$suite" --envs "$env" --replay-ratios 1 --seeds $SEEDS --root "$ROOT" \
    --reset-interval "$reset" --run --workers "$WORKERS" -- "$@" || status=1
}
start=$(date +%s)
for part in $PARTS; do
  case $part in
    sac) need rde_sac.py "${SAC[@]}"; sweep dmc Pendulum-v1 $SAC_RESET "${SAC[@]}" ;;
    cartpole) need rde_dqn.py "${CARTPOLE[@]}"; sweep minigrid CartPole-v1 $CARTPOLE_RESET "${CARTPOLE[@]}" ;;
    minigrid) need rde_dqn.py "${MINIGRID[@]}"; sweep minigrid MiniGrid-Empty-5x5-v0 $MINIGRID_RESET "${MINIGRID[@]}" ;;
    *) echo "collapse.sh: unknown part '$part' (sac, cartpole, minigrid)" >&2; exit 2 ;;
  esac
done
echo "collapse.sh: runs took $(( $(date +%s) - start )) s" >&2
"$PYTHON" report.py "$ROOT" --out "$OUT" --window 3000 || status=1
exit $status
