"""rde_sac.py's and rde_wcsac.py's speed, side by side in one run: rde_sac.py at N = 1 against a plain-torch SAC loop
doing its work (plain_loops.py); N = 2 over N = 1 at 256 units for both scripts, beside its floor (common.py); one
gradient step of Table 4's RDE+SAC (N = 2, 1024 units, batch 1024, humanoid-run's sizes). Steps per second are the
scripts' own (progress.csv, evaluation left out) after learning starts; settings alternate round by round.

    python benchmarks/throughput.py                  # about 10 minutes on 2 CPU cores
    python benchmarks/throughput.py --rounds 1 --before DIR
"""
import argparse
import os
import statistics
import sys
import timeit

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_sac  # noqa: E402
import rde_wcsac  # noqa: E402
from common import (cleanrl_sps, machine_line, print_against, print_cost_table, rounds_table, script_from,  # noqa: E402
                    script_sps)
from plain_loops import plain_sac  # noqa: E402

# RR 1, no resets, 1000 random steps first, no evaluation but the last.
FLAGS = ["--reset-interval", "0", "--learning-starts", "1000", "--eval-interval", "10000000"]
# Pendulum-v1 (200-step episodes), 2 x 256 units, batch 256, Adam 3e-4.
PENDULUM = ["--env", "Pendulum-v1", "--num-members", "1", "--hidden-size", "256", "--batch-size", "256", *FLAGS]
# N = 2 against N = 1 at 256 units and batch 256 on 1000-step MuJoCo tasks (Table 9's sizes for WCSAC).
COST = {"rde_sac cheetah-run": (rde_sac, ["--env", "cheetah-run", "--hidden-size", "256", "--batch-size", "256"]),
        "rde_wcsac HalfCheetahSpeedLimit": (rde_wcsac, ["--env", "HalfCheetahSpeedLimit"])}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="steps after learning starts, per measurement")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the side-by-side measurements")
    p.add_argument("--before", metavar="DIR", help="a checkout of an earlier commit (git worktree add DIR COMMIT): "
                   "its scripts run in the same rounds, in every table")
    p.add_argument("--cleanrl", metavar="DIR", help="a CleanRL checkout: its sac_continuous_action.py beside")
    p.add_argument("--cleanrl-python", default=sys.executable, help="the Python to run CleanRL with")
    args = p.parse_args(argv)
    before = {m: script_from(args.before, m.__name__) for m in (rde_sac, rde_wcsac)} if args.before else {}
    total = ["--total-timesteps", str(1000 + args.steps)]
    print(f"# rde_sac.py / rde_wcsac.py throughput: {machine_line(torch.device('cpu'))}", flush=True)

    def pendulum(name):
        if name == "plain":
            return plain_sac(steps=args.steps)
        if name == "CleanRL":
            return cleanrl_sps(args.cleanrl, args.cleanrl_python, "sac_continuous_action.py", 1000, args.steps,
                               "Pendulum-v1", "--batch-size", "256")
        return script_sps(before[rde_sac] if name == "before" else rde_sac, PENDULUM + total, 1000)
    sps = rounds_table(pendulum, ["plain", "rde_sac", *(["before"] if before else []),
                                  *(["CleanRL"] if args.cleanrl else [])], args.rounds)
    print(f"\n## N = 1 against a plain-torch SAC loop: Pendulum-v1, 2 x 256, batch 256, RR 1, {args.steps} steps "
          "(target >= 1)")
    print_against(sps, "rde_sac", "plain")
    if before:  # --before's rde_sac.py, in the same rounds
        print_against(sps, "rde_sac", "before")
    if args.cleanrl:  # CleanRL's own SAC (its actor every second step, twice: the same updates per step)
        print_against(sps, "rde_sac", "CleanRL")
    print(f"\n## N = 2 against N = 1 at 256 units, batch 256, RR 1, {args.steps} steps (target <= 1.3)")
    tasks = [(name, {"": m, **({"before": before[m]} if before else {})}, [*flags, *FLAGS, *total], 1000, True)
             for name, (m, flags) in COST.items()]
    print_cost_table("script and task", tasks, args.rounds)
    steppers = {"this": paper_scale_stepper(rde_sac)}
    if before:
        steppers["before"] = paper_scale_stepper(before[rde_sac])
    times = rounds_table(lambda name: steppers[name](), list(steppers), 2 * args.rounds)
    seconds = {name: statistics.median(t) for name, t in times.items()}
    print("\n## Table 4's RDE+SAC (N = 2, 2 x 1024 units, batch 1024, humanoid-run: obs 67, action 21)")
    print(f"{seconds['this']:.2f} s per gradient step: RR 4's 4e6 gradient steps take "
          f"{4e6 * seconds['this'] / 86400:.0f} days")
    if before:
        print(f"before: {seconds['before']:.2f} s per gradient step (medians of {2 * args.rounds} alternating rounds)")


def paper_scale_stepper(script):
    """A function timing sac_update of `script` (rde_sac) at Table 4's sizes: the median seconds of three steps. The
    ensemble and its buffer are built once, here, and one step warms up."""
    ens = script.Ensemble(2, 67, 21, 1024, -np.ones(21), np.ones(21), 1.0)
    optimizers, rb = script.make_optimizers(ens, 1e-4), script.ReplayBuffer(5000, 67, 21, "cpu")
    rng = np.random.default_rng(0)
    for _ in range(5000):
        rb.add(rng.standard_normal(67), rng.uniform(-1, 1, 21), 0.0, rng.standard_normal(67), False)

    def step():
        script.sac_update(ens, optimizers, rb.sample(1024), 0.99, 0.005, -21.0)
    step()
    return lambda: statistics.median(timeit.repeat(step, number=1, repeat=3))


if __name__ == "__main__":
    main()
