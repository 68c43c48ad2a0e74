"""rde_sac.py's and rde_wcsac.py's speed, measured side by side in one run: rde_sac.py at N = 1 against a
plain-torch SAC loop of the same networks, batch and schedule (benchmarks/plain_loops.py), and the cost of
N = 2 over N = 1 at 256 units for both scripts, beside its floor on this machine (one member's matrix-product
FLOPs at the fastest rate it multiplies matrices; benchmarks/common.py). Steps per second are the script's own
(its progress.csv, evaluation left out), after learning starts; settings alternate round by round. Last, one
gradient step of Table 4's RDE+SAC (N = 2, 1024 units, batch 1024, humanoid-run's sizes; the median over twice
--rounds rounds): what paper scale costs here.

    python benchmarks/throughput.py                  # about 10 minutes on 2 CPU cores
    python benchmarks/throughput.py --rounds 1

With --before DIR (a checkout of an earlier commit: `git worktree add DIR COMMIT`) that checkout's scripts run in the
same rounds beside these, in every table, so that a change's effect reads off one run of one machine.
"""
import argparse
import os
import statistics
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_sac  # noqa: E402
import rde_wcsac  # noqa: E402
from common import (machine_line, matmul_rate, member_flops_per_step, print_against_plain,  # noqa: E402
                    print_cost_header, print_cost_legend, print_cost_table, print_ratios, rounds_table, script_from,
                    script_sps, step_timer)
from plain_loops import plain_sac  # noqa: E402

# Pendulum-v1 (200-step episodes), 2 x 256 units, batch 256, Adam 3e-4, RR 1, 1000 random steps first.
PENDULUM = ["--env", "Pendulum-v1", "--num-members", "1", "--reset-interval", "0", "--learning-starts", "1000",
            "--hidden-size", "256", "--batch-size", "256", "--eval-interval", "10000000"]
# N = 2 against N = 1 at 256 units and batch 256 on 1000-step MuJoCo tasks.
COST = {"rde_sac cheetah-run": (rde_sac, ["--env", "cheetah-run", "--hidden-size", "256", "--batch-size", "256"]),
        "rde_wcsac HalfCheetahSpeedLimit": (rde_wcsac, ["--env", "HalfCheetahSpeedLimit"])}  # Table 9: 256, 256


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="steps after learning starts, per measurement")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the side-by-side measurements")
    p.add_argument("--before", metavar="DIR", help="a checkout of an earlier commit: its scripts run beside")
    args = p.parse_args(argv)
    before = {m: script_from(args.before, m.__name__) for m in (rde_sac, rde_wcsac)} if args.before else {}
    device = torch.device("cpu")
    print(f"# rde_sac.py / rde_wcsac.py throughput: {machine_line(device)}", flush=True)

    def pendulum(name):
        if name == "plain":
            return plain_sac(steps=args.steps)
        return script_sps(before[rde_sac] if name == "before" else rde_sac,
                          PENDULUM + ["--total-timesteps", str(1000 + args.steps)], 1000)
    sps = rounds_table(pendulum, ["plain", "rde_sac"] + (["before"] if before else []), args.rounds)
    print(f"\n## N = 1 against a plain-torch SAC loop: Pendulum-v1, 2 x 256, batch 256, RR 1, {args.steps} steps")
    print_against_plain(sps, "rde_sac")
    if before:
        print(f"\n## the same for {args.before}'s rde_sac.py (before), in the same rounds")
        print_against_plain(sps, "before")
        print_ratios(sps, "rde_sac", "before")
    print(f"\n## N = 2 against N = 1 at 256 units, batch 256, RR 1, {args.steps} steps (target <= 1.3)")
    rate = matmul_rate(256, 256)
    print(f"# the fastest matrix product here: {rate / 1e9:.0f} GFLOP/s (benchmarks/common.py matmul_rate)")
    print_cost_header("script and task")
    for name, (module, flags) in COST.items():
        flags = flags + ["--reset-interval", "0", "--learning-starts", "1000", "--eval-interval", "10000000"]
        member_flops = member_flops_per_step(module, flags)

        def run(script, n, flags=flags):
            return script_sps(script, flags + ["--num-members", str(n), "--total-timesteps", str(1000 + args.steps)],
                              1000)
        scripts = {"": module, **({"before": before[module]} if before else {})}
        print_cost_table(f"{name} ({member_flops / 1e9:.2f} GFLOP)", run, scripts, args.rounds, member_flops, rate)
    print_cost_legend()
    steppers = {"rde_sac": paper_scale_stepper(rde_sac), **({"before": paper_scale_stepper(before[rde_sac])}
                                                             if before else {})}
    times = rounds_table(lambda name: steppers[name](), list(steppers), 2 * args.rounds)
    seconds = statistics.median(times["rde_sac"])
    print(f"\n## Table 4's RDE+SAC (N = 2, 2 x 1024 units, batch 1024, humanoid-run: obs 67, action 21)\n"
          f"{seconds:.2f} s per gradient step: RR 4's 4e6 gradient steps take {4e6 * seconds / 86400:.0f} days")
    if before:
        print(f"before: {statistics.median(times['before']):.2f} s per gradient step")
        print_ratios(times, "rde_sac", "before")  # of times: under 1 is faster


def paper_scale_stepper(script):
    """A function timing sac_update of `script` (rde_sac) at Table 4's sizes: seconds per step, the median of
    three steps (the first call warms up); the ensemble and its buffer are built once, here."""
    ens = script.Ensemble(2, 67, 21, 1024, -np.ones(21), np.ones(21), 1.0)
    optimizers, rb = script.make_optimizers(ens, 1e-4), script.ReplayBuffer(5000, 67, 21, "cpu")
    rng = np.random.default_rng(0)
    for _ in range(5000):
        rb.add(rng.standard_normal(67), rng.uniform(-1, 1, 21), 0.0, rng.standard_normal(67), False)
    return step_timer(lambda: script.sac_update(ens, optimizers, rb.sample(1024), 0.99, 0.005, -21.0), 3)


if __name__ == "__main__":
    main()
