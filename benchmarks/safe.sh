#!/usr/bin/env bash
# The safe part of the mini-reproduction (Sec. 5, Fig. 6): WCSAC, SR+WCSAC and RDE+WCSAC on SafetyPointGoal1-v0
# (the safety stack: bash setup_safety.sh), 3 seeds, RR 1, with resets far more frequent than Table 9's and smaller
# networks, in two parts (below): mini about 55 minutes on 2 CPU cores (3264 s on 2026-12-14 with the multiplier of
# that day), long about 40 and 65 minutes on one core. Then report.py writes docs/safe/ (Fig. 6's rows) and long/.
#   bash benchmarks/safe.sh                              # runs under runs/safe, report into docs/safe
#   PARTS=mini SEEDS="1" bash benchmarks/safe.sh         # one part, one seed: a quick look
# Runs already complete are skipped (sweep.py), so an interrupted reproduction continues where it stopped.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}  # main stack: sweep, report
SAFETY_PYTHON=${SAFETY_PYTHON:-.venv-safety/bin/python}
ROOT=${ROOT:-runs/safe}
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
# Parts: mini   the three methods, 3 seeds, as WCSAC's code runs them (the defaults: softplus multiplier at 50 x lr,
#               damping 10, the linear cost head), under $ROOT/authors;
#        long   WCSAC and RDE+WCSAC, one seed, 200k steps, the defaults, T_reset 100000 (RDE resets every 50k),
#               under $ROOT/long: does the episode cost approach the limit with time?
# (The part fix, --cost-head softplus, went with that flag on 2026-12-19: it raised the cost, docs/reproduce.md.)
#        control  --cost-control (issue 32, fixed here before its runs, 2026-12-19): RDE+WCSAC with each of wcsac (the
#               default, rerun: today's code no longer repeats the mini part's runs to the digit), clip, ensemble
#               and pid, 3 seeds, under $ROOT/control; then WCSAC with the best candidate: the most seeds whose
#               training cost per episode over the second half is at or under 25, then the highest mean final test
#               return. $OUT/control: report.py --label-by cost_control.
PARTS=${PARTS:-mini long control}
start=$(date +%s)
status=0
sweep() {  # sweep ROOT RESET SEEDS METHODS FLAGS...
  local root=$1 reset=$2 seeds=$3 methods=$4
  shift 4
  # shellcheck disable=SC2086  # SEEDS and METHODS are lists
  "$PYTHON" sweep.py --suite safe --envs SafetyPointGoal1-v0 --seeds $seeds --methods $methods --root "$root" \
    --reset-interval "$reset" --python "$SAFETY_PYTHON" --run --workers "$WORKERS" -- "$@" || status=1
}
[[ " $PARTS " == *" mini "* ]] && sweep "$ROOT/authors" "$RESET" "$SEEDS" "X SR+X RDE+X" "${FLAGS[@]}"
[[ " $PARTS " == *" long "* ]] && sweep "$ROOT/long" 100000 1 "X RDE+X" "${FLAGS[@]}" --total-timesteps 200000 \
  --eval-interval 10000
if [[ " $PARTS " == *" control "* ]]; then
  pids=()  # two chains of one run at a time: 3 seeds per candidate would leave a core idle in each sweep of 2
  for chain in "wcsac clip" "ensemble pid"; do
    (WORKERS=1; for c in $chain; do sweep "$ROOT/control/$c" "$RESET" "$SEEDS" RDE+X "${FLAGS[@]}" --cost-control "$c"
     done; exit $status) & pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  best=$("$PYTHON" - "$ROOT/control" <<'PY'
import csv, glob, os, statistics, sys
score = {}
for c in ["clip", "ensemble", "pid"]:
    runs = glob.glob(os.path.join(sys.argv[1], c, "**", "RDE+WCSAC_rr1", "seed*"), recursive=True)
    cost = [statistics.mean(float(r["episodic_cost"]) for r in csv.DictReader(open(os.path.join(run, "progress.csv")))
                            if int(r["global_step"]) > 30000) for run in runs]
    ret = [float(list(csv.DictReader(open(os.path.join(run, "evals.csv"))))[-1]["return_mean"]) for run in runs]
    score[c] = (sum(x <= 25 for x in cost), statistics.mean(ret)) if runs else (-1, 0)
print(max(score, key=score.get))
PY
)
  echo "safe.sh: the best candidate for WCSAC: $best" >&2
  sweep "$ROOT/control/$best" "$RESET" "$SEEDS" X "${FLAGS[@]}" --cost-control "$best"
fi
echo "safe.sh: runs took $(( $(date +%s) - start )) s" >&2
# The columns of every run's progress.csv that back docs/safe's claims (episode cost, lambda, the critic's CVaR on
# the minibatches), small enough to commit: $OUT/progress/<part>_<method>_seed<k>.csv.
"$PYTHON" - "$ROOT" "$OUT/progress" <<'PY' || status=1
import csv, glob, json, os, sys
root, out = sys.argv[1:]
os.makedirs(out, exist_ok=True)
for path in sorted(glob.glob(os.path.join(root, "*", "**", "progress.csv"), recursive=True)):
    run = os.path.dirname(path)
    config = json.load(open(os.path.join(run, "config.json")))
    evals = list(csv.DictReader(open(os.path.join(run, "evals.csv"))))
    if not evals or int(evals[-1]["global_step"]) != config["total_timesteps"]:
        continue  # an unfinished run backs nothing
    rows = list(csv.DictReader(open(path)))
    keep = [k for k in (rows[0] if rows else []) if k in ("global_step", "episodic_return", "episodic_cost",
            "cumulative_cost", "cvar") or k.startswith("lambda_")]
    name = f"{os.path.relpath(run, root).split(os.sep)[0]}_{config['method']}_seed{config['seed']}.csv"
    with open(os.path.join(out, name), "w", newline="") as f:
        w = csv.DictWriter(f, keep, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
PY
[ -d "$ROOT/authors" ] && { "$PYTHON" report.py "$ROOT/authors" --out "$OUT" --window 5000 || status=1; }
[ -d "$ROOT/control" ] && { "$PYTHON" report.py "$ROOT/control" --out "$OUT/control" --window 5000 --label-by cost_control ||
  status=1; }
[ -d "$ROOT/long" ] && { "$PYTHON" report.py "$ROOT/long" --out "$OUT/long" --window 10000 || status=1; }
exit $status
