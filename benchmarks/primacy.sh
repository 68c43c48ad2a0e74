#!/usr/bin/env bash
# The primacy-bias claim at a scale 2 CPU cores can run (the paper's Fig. 2: the base agent loses sample
# efficiency as the replay ratio grows, a reset recovers it, RDE recovers it without collapses). Two parts:
#   pilot  one seed each of the base agent (SAC, one member, no reset) in the candidate settings, to find one where
#          it is clearly hurt: RR 1 against RR 8, and RR 1 with and without a priming burst (--prime-updates:
#          Nikishin et al. 2022, Sec. 3). Only the base agent: the pilot picks the setting, not the winner.
#   study  in the setting the pilot picked (fixed below before the study was run): SAC at RR 1, and SAC, SR+SAC
#          and RDE+SAC in the hurt setting, 3 seeds each; then report.py writes docs/primacy/.
#   bash benchmarks/primacy.sh                  # both parts (run folders under runs/primacy)
#   PARTS=study SEEDS="1" bash benchmarks/primacy.sh
# Runs already complete are skipped (sweep.py), so an interrupted study continues where it stopped.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}
ROOT=${ROOT:-runs/primacy}
OUT=${OUT:-docs/primacy}
SEEDS=${SEEDS:-1 2 3}
WORKERS=${WORKERS:-2}
PARTS=${PARTS:-pilot study measure2 pilot2 study2}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # one thread per run: WORKERS runs share the cores

# DMC cheetah-run (a paper task, Table 5), 30k env steps, 1000 random steps first, an evaluation of 3 episodes every
# 2000 steps. Networks: 256 units and batch 256 (Table 4: 1024 and 1024) where the run is at RR 1; the RR 8 pair
# uses 64 units and batch 128, since at 256 one RR 8 run takes about 45 minutes on one core here.
TASK=cheetah-run
PILOT_TASKS="cheetah-run finger-spin"  # finger-spin: a task SAC learns within the pilot's 30k steps
FLAGS=(--total-timesteps 30000 --learning-starts 1000 --eval-interval 2000 --eval-episodes 3)
BIG=(--hidden-size 256 --batch-size 256)
SMALL=(--hidden-size 64 --batch-size 128)
PRIME=50000  # Nikishin et al. 2022, Sec. 3: 1e5 updates on the first 100 transitions; here 5e4 on the first 1000
status=0
if [[ " $PARTS " == *" pilot "* ]]; then  # run on 2026-12-16: two sweeps at a time, a core each
  "$PYTHON" sweep.py --suite dmc --envs "$TASK" --methods X --replay-ratios 1 --seeds 1 --root "$ROOT/pilot" \
    --run --workers 1 -- "${FLAGS[@]}" "${BIG[@]}" || status=1
  "$PYTHON" sweep.py --suite dmc --envs "$TASK" --methods X --replay-ratios 1 --seeds 1 --root "$ROOT/pilot-primed" \
    --run --workers 1 -- "${FLAGS[@]}" "${BIG[@]}" --prime-updates "$PRIME" || status=1
  "$PYTHON" sweep.py --suite dmc --envs $PILOT_TASKS --methods X --replay-ratios 1 --seeds 1 \
    --root "$ROOT/pilot-small-primed" --run --workers 1 -- "${FLAGS[@]}" "${SMALL[@]}" --prime-updates "$PRIME" ||
    status=1
  "$PYTHON" sweep.py --suite dmc --envs $PILOT_TASKS --methods X --replay-ratios 1 --seeds 1 \
    --root "$ROOT/pilot-small" --run --workers 1 -- "${FLAGS[@]}" "${SMALL[@]}" || status=1
  "$PYTHON" sweep.py --suite dmc --envs "$TASK" --methods X --replay-ratios 8 --seeds 1 --root "$ROOT/pilot-small" \
    --run --workers 1 -- "${FLAGS[@]}" "${SMALL[@]}" || status=1
fi
# The study, fixed after the pilot and before any SR or RDE run: priming, with the small networks (at RR 8 the base
# agent learned faster than at RR 1 within 30k steps; priming hurt it at both sizes, and the small ones cost a fifth).
# T_reset 10000 gradient steps: SR+SAC resets at 10k, 20k (and 30k, after the last evaluation), RDE+SAC's every 5k.
STUDY_RESET=10000
if [[ " $PARTS " == *" study "* ]]; then
  # shellcheck disable=SC2086  # SEEDS is a list
  "$PYTHON" sweep.py --suite dmc --envs "$TASK" --methods X --replay-ratios 1 --seeds $SEEDS \
    --root "$ROOT/study/unprimed" --run --workers "$WORKERS" -- "${FLAGS[@]}" "${SMALL[@]}" || status=1
  # shellcheck disable=SC2086
  "$PYTHON" sweep.py --suite dmc --envs "$TASK" --methods X SR+X RDE+X --replay-ratios 1 --seeds $SEEDS \
    --reset-interval "$STUDY_RESET" --root "$ROOT/study/primed" --run --workers "$WORKERS" -- "${FLAGS[@]}" \
    "${SMALL[@]}" --prime-updates "$PRIME" || status=1
  for score in final auc; do  # final return and area under the curve; raw returns (one task)
    "$PYTHON" report.py "$ROOT/study" --label-by prime_updates --normalise raw --score "$score" --window 4000 \
      --out "$OUT/$score" $([ "$score" = auc ] && echo --no-figures) || status=1
  done
fi
# The second study (2026-12-19): a task a CPU learns within a few thousand steps, with T_reset long enough for a
# reset agent to relearn. Step 1 (measure2): unprimed SAC on Pendulum-v1 (seeds 101-104, used nowhere else), 64 units
# and batch 128, 20k env steps, 1000 random first, 5 evaluation episodes every 500 steps; benchmarks/relearn.py reads
# the gradient steps each run takes to reach 90% of its plateau. T_reset is set below to at least 3 times the
# longest of them before any SR or RDE run.
P2=(--total-timesteps 20000 --learning-starts 1000 --eval-interval 500 --eval-episodes 5 "${SMALL[@]}")
if [[ " $PARTS " == *" measure2 "* ]]; then
  "$PYTHON" sweep.py --suite dmc --envs Pendulum-v1 --methods X --replay-ratios 1 --seeds 101 102 103 104 \
    --root "$ROOT/2/measure" --run --workers "$WORKERS" -- "${P2[@]}" || status=1
  "$PYTHON" benchmarks/relearn.py "$ROOT"/2/measure/dmc/Pendulum-v1/SAC_rr1/seed* || status=1
fi
# Measured (2026-12-19): 6000, 6000, 5000 and 11000 gradient steps to 90% of the plateau (seeds 101-104). The longest,
# 11000, sets T_reset = 33000 gradient steps. SR+SAC resets at 33k and 66k; RDE+SAC's two members in turn every 16.5k,
# each twice by 66k. The runs are 80k env steps long: 11k steps (the longest relearning) after the last reset, and
# 1000 random steps first. Step 2 (pilot2): the priming strength, on seeds 201-203 (used nowhere else), SAC primed
# by 10000 or 50000 updates on the first 1000 transitions, 20k steps as step 1 (whose runs are its unprimed
# reference). Rule, fixed before the pilot: the strength with the most seeds whose area under the curve (the mean
# evaluation return over the run) is below the lowest of step 1's; a tie goes to the smaller strength.
RESET2=33000
if [[ " $PARTS " == *" pilot2 "* ]]; then
  for prime in 10000 50000; do
    "$PYTHON" sweep.py --suite dmc --envs Pendulum-v1 --methods X --replay-ratios 1 --seeds 201 202 203 \
      --root "$ROOT/2/pilot-prime$prime" --run --workers "$WORKERS" -- "${P2[@]}" --prime-updates $prime || status=1
  done
  for run in "$ROOT"/2/measure "$ROOT"/2/pilot-prime*; do  # the area: report.py --score auc's mean return
    "$PYTHON" - "$run"/dmc/Pendulum-v1/SAC_rr1/seed* <<'PY' || status=1
import csv, os, sys
for run in sys.argv[1:]:
    rows = list(csv.DictReader(open(os.path.join(run, "evals.csv"))))
    print(f"{run}: area {sum(float(r['return_mean']) for r in rows) / len(rows):.1f}, last {rows[-1]['return_mean']}")
PY
  done
fi
# Step 2 measured (2026-12-20, seeds 201-203; step 1's lowest area -662.9): primed by 10000 updates, areas -362.6,
# -557.0, -421.4 (none below); by 50000, -1361.2, -601.9, -1558.1 (two below: seeds 201 and 203 never recovered within
# 20k steps, last evaluations -1567 and -1577; seed 202 did, -95). The rule picks 50000.
# Step 3 (study2), fixed here before any of its runs: SAC unprimed, and SAC, SR+SAC and RDE+SAC primed by 50000
# updates, seeds 301-308 (used nowhere else), 80k env steps, T_reset 33000, 1000 random steps first, 5 evaluation
# episodes every 1000 steps. Scores: the final return (the mean of the last 5 evaluations, 76k-80k) and the area (the
# mean evaluation return over the run), IQM with 95% intervals over the 8 seeds (report.py --normalise raw), and the
# per-seed table (runs.csv). Seed by seed in chains of one run at a time, so that partial results stay balanced.
PRIME2=50000
P3=(--total-timesteps 80000 --learning-starts 1000 --eval-interval 1000 --eval-episodes 5 "${SMALL[@]}")
SEEDS3=${SEEDS3:-301 302 303 304 305 306 307 308}
if [[ " $PARTS " == *" study2 "* ]]; then
  CHAINS=${CHAINS:-2}  # chains of one run at a time (one per core); seed k goes to chain k mod CHAINS
  chains=(); pids=()
  j=0; for seed in $SEEDS3; do chains[j % CHAINS]+=" $seed"; j=$((j + 1)); done
  for ((i = 0; i < CHAINS; i++)); do
    (for seed in ${chains[i]}; do
       "$PYTHON" sweep.py --suite dmc --envs Pendulum-v1 --methods X --replay-ratios 1 --seeds "$seed" \
         --root "$ROOT/2/study/unprimed" --run --workers 1 -- "${P3[@]}" || exit 1
       "$PYTHON" sweep.py --suite dmc --envs Pendulum-v1 --methods X SR+X RDE+X --replay-ratios 1 --seeds "$seed" \
         --reset-interval "$RESET2" --root "$ROOT/2/study/primed" --run --workers 1 -- "${P3[@]}" \
         --prime-updates "$PRIME2" || exit 1
     done) & pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  for score in final auc; do
    "$PYTHON" report.py "$ROOT/2/study" --label-by prime_updates --normalise raw --score "$score" --last-evals 5 \
      --window 11000 --out "$OUT/2/$score" $([ "$score" = auc ] && echo --no-figures) || status=1
  done
fi
exit $status
