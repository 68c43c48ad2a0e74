"""How long the base agent takes to learn, and a reset agent to relearn, read from runs' evals.csv and resets.csv.

    python benchmarks/relearn.py runs/primacy2/measure/dmc/Pendulum-v1/SAC_rr1/seed*

Per run: the first evaluation (the untrained actor), the plateau (the mean of the evaluations in the run's last
quarter), and the gradient steps until an evaluation first reaches 90% of the way from the first to the plateau.
For each reset in the run: the evaluation just before it and the gradient steps after it until an evaluation is
back at 90% of the way from the first evaluation to that one (None: not within the run). Env steps are turned into
gradient steps by the run's own learning_starts and replay ratio (config.json).
"""
import csv
import json
import os
import sys


def rows(path):
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def reached(evals, after, level):
    """The first evaluation step after `after` whose return is at or past `level`."""
    return next((e["global_step"] for e in evals if e["global_step"] > after and e["return_mean"] >= level), None)


def main(folders):
    for run in folders:
        cfg = json.load(open(os.path.join(run, "config.json")))
        evals = rows(os.path.join(run, "evals.csv"))
        resets = rows(os.path.join(run, "resets.csv")) if os.path.exists(os.path.join(run, "resets.csv")) else []
        grad = lambda env_step: None if env_step is None else round(  # noqa: E731
            (env_step - cfg["learning_starts"]) * cfg["replay_ratio"])
        first, last = evals[0]["return_mean"], evals[-1]["global_step"]
        late = [e["return_mean"] for e in evals if e["global_step"] > 0.75 * last]
        plateau = sum(late) / len(late)
        line = (f"{run}: first {first:.1f}, plateau {plateau:.1f}, 90% at "
                f"{grad(reached(evals, 0, first + 0.9 * (plateau - first)))} gradient steps")
        for r in resets:
            before = [e["return_mean"] for e in evals if e["global_step"] <= r["global_step"]][-1]
            back = reached(evals, r["global_step"], first + 0.9 * (before - first))
            line += (f"; reset of member {int(r['member'])} at {int(r['grad_step'])}: before {before:.1f}, back after "
                     f"{None if back is None else grad(back) - int(r['grad_step'])}")
        print(line)


if __name__ == "__main__":
    main(sys.argv[1:])
