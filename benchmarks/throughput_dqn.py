"""rde_dqn.py's speed, measured side by side in one run: N = 1 against a plain-torch DQN loop of the same network,
batch and schedule (benchmarks/plain_loops.py), and the cost of N = 2 over N = 1 on MiniGrid's 256-unit MLP (beside
its floor, as in throughput.py) and Atari's Nature CNN; then the replay buffer's resident memory for 1e5 Atari
transitions. Steps per second are the script's own (its progress.csv, evaluation left out), after learning starts;
settings alternate round by round.

    python benchmarks/throughput_dqn.py              # about 8 minutes on 2 CPU cores
    python benchmarks/throughput_dqn.py --rounds 1 --no-memory

With --cleanrl DIR (a checkout of github.com/vwxyzjn/cleanrl) the CartPole table adds CleanRL's own cleanrl/dqn.py,
run by --cleanrl-python (an environment with CleanRL's requirements: torch, gymnasium 0.29.1, tyro, tensorboard),
and the plain loop doing CleanRL's work (its 120-84 MLP, MSE loss, no gradient clipping), so that each script's
overhead over the same work reads off beside the raw steps per second. CleanRL's rate is computed from its printed
SPS lines (steps since its start over time since its start) as the steps between the first and the last line
after learning starts over the time between them.

With --before DIR (a checkout of an earlier commit: `git worktree add DIR COMMIT`) that checkout's rde_dqn.py runs in
the same rounds beside this one, in every table, so that a change's effect reads off one run of one machine.
"""
import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_dqn as R  # noqa: E402
from common import (machine_line, matmul_rate, member_flops_per_step, print_against_plain,  # noqa: E402
                    print_cost_header, print_cost_legend, print_cost_table, print_ratios, rounds_table, script_from,
                    script_sps)
from plain_loops import plain_dqn  # noqa: E402

# CartPole-v1 with rde_dqn.py's classic-control defaults: 4 x 64 MLP, Adam 2.5e-4, batch 128, a hard target copy
# every 500 steps, one gradient step per environment step (RR 1), 1000 random steps first.
CARTPOLE = ["--env", "CartPole-v1", "--num-members", "1", "--reset-interval", "0", "--learning-starts", "1000",
            "--batch-size", "128", "--eval-interval", "10000000"]
# N = 2 against N = 1: Table 8's MiniGrid MLP (256 units, batch 256, RMSprop) and Table 7's Atari CNN (batch 32).
COST = {"MiniGrid-FourRooms-v0 (MLP 256, batch 256)": ["--env", "MiniGrid-FourRooms-v0", "--learning-starts", "1000",
                                                       "--reset-interval", "0", "--eval-interval", "10000000"],
        "ALE/Breakout-v5 (Nature CNN, batch 32)": ["--env", "Breakout", "--learning-starts", "500",
                                                   "--reset-interval", "0", "--eval-interval", "10000000"]}


def rss_mib():
    with open("/proc/self/status") as f:  # Linux: VmRSS, the resident set of this process
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def buffer_memory(n, device):
    before = rss_mib()
    rb = R.ReplayBuffer(n, (84, 84), torch.uint8, 4, device)
    frames = np.random.default_rng(0).integers(0, 256, (64, 4, 84, 84), dtype=np.uint8)
    start = time.perf_counter()
    for t in range(n):
        episode_end = t % 2000 == 1999  # whole games of 2000 steps: one extra slot each
        rb.add(frames[t % 64], t % 6, 1.0, episode_end, frames[(t + 1) % 64], episode_end)
    add_us = (time.perf_counter() - start) / n * 1e6
    tensors = [rb.frames, rb.action, rb.reward, rb.terminal, rb.first, rb.valid]
    held = sum(x.numel() * x.element_size() for x in tensors) / 2**20
    stacked_twice = n * 2 * 4 * 84 * 84 / 2**20  # what storing obs and next_obs stacks would take
    return rss_mib() - before, held, stacked_twice, add_us


def cleanrl_sps(checkout, python, steps, learning_starts=1000):
    """Steps per second of CleanRL's dqn.py on CartPole-v1 after learning starts, at the plain loop's settings."""
    out = subprocess.run([python, os.path.join(checkout, "cleanrl", "dqn.py"), "--env-id", "CartPole-v1",
                          "--total-timesteps", str(learning_starts + steps + 1), "--learning-starts",
                          str(learning_starts), "--batch-size", "128", "--train-frequency", "1",
                          "--target-network-frequency", "500", "--buffer-size", "50000", "--no-cuda"],
                         cwd=tempfile.mkdtemp(prefix="cleanrl_"), env={**os.environ, "PYTHONPATH": checkout},
                         capture_output=True, text=True, check=True).stdout
    sps = [int(x) for x in re.findall(r"^SPS: (\d+)$", out, re.M)]  # one at each step 1100, 1200, ... (of 100)
    first, last = learning_starts + 100, learning_starts + 100 * len(sps)
    return (last - first) / (last / sps[-1] - first / sps[0])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3000, help="CartPole steps after learning starts, per measurement")
    p.add_argument("--cost-steps", type=int, default=1200, help="MiniGrid steps after learning starts (Atari: half)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the side-by-side measurements")
    p.add_argument("--memory", action=argparse.BooleanOptionalAction, default=True,
                   help="also fill a 1e5-transition Atari buffer and report its resident memory")
    p.add_argument("--cleanrl", metavar="DIR", help="a CleanRL checkout: add its dqn.py to the CartPole table")
    p.add_argument("--cleanrl-python", default=sys.executable, help="the Python that runs CleanRL's dqn.py")
    p.add_argument("--before", metavar="DIR", help="a checkout of an earlier commit: its rde_dqn.py runs beside")
    args = p.parse_args(argv)
    before = script_from(args.before, "rde_dqn") if args.before else None
    device = torch.device("cpu")
    print(f"# rde_dqn.py throughput: {machine_line(device)}", flush=True)

    def cartpole(name):
        if name == "plain":
            return plain_dqn(steps=args.steps)
        if name == "plain (CleanRL's work)":
            return plain_dqn(steps=args.steps, hidden_sizes=(120, 84), huber=False, max_grad_norm=None)
        if name == "CleanRL":
            return cleanrl_sps(args.cleanrl, args.cleanrl_python, args.steps)
        return script_sps(before if name == "before" else R, CARTPOLE + ["--total-timesteps", str(1000 + args.steps)],
                          1000)
    names = (["plain", "rde_dqn"] + (["before"] if before else [])
             + (["plain (CleanRL's work)", "CleanRL"] if args.cleanrl else []))
    sps = rounds_table(cartpole, names, args.rounds)
    print(f"\n## N = 1 against a plain-torch DQN loop: CartPole-v1, 4 x 64 MLP, batch 128, RR 1, {args.steps} steps")
    print_against_plain(sps, "rde_dqn")
    if before:
        print(f"\n## the same for {args.before}'s rde_dqn.py (before), in the same rounds")
        print_against_plain(sps, "before")
        print_ratios(sps, "rde_dqn", "before")
    if args.cleanrl:
        print(f"\n## against CleanRL's dqn.py (its 120-84 MLP, MSE loss, no clipping; same task, batch, schedule)")
        print(f"{'round':>6} {'rde_dqn':>8} {'CleanRL':>8} {'rde_dqn/CleanRL':>16} {'plain':>7} "
              f"{'plain(CleanRL work)':>20} {'rde_dqn/plain':>14} {'CleanRL/plain(its work)':>24}")
        rounds, its_work = [dict(zip(names, r)) for r in zip(*(sps[n] for n in names))], "plain (CleanRL's work)"
        for i, r in [*enumerate(rounds, start=1), ("median", {n: statistics.median(sps[n]) for n in names})]:
            print(f"{i:>6} {r['rde_dqn']:>8.1f} {r['CleanRL']:>8.1f} {r['rde_dqn'] / r['CleanRL']:>16.2f} "
                  f"{r['plain']:>7.1f} {r[its_work]:>20.1f} {r['rde_dqn'] / r['plain']:>14.2f} "
                  f"{r['CleanRL'] / r[its_work]:>24.2f}", flush=True)
        print("# the median row: each column's median over rounds, its ratios of those medians")
        if before:
            print_ratios(sps, "before", "CleanRL")
    print("\n## N = 2 against N = 1 (RR 1; target: MLP <= 1.3, CNN <= 1.8)")
    rate = matmul_rate(256, 256)
    print(f"# the fastest matrix product here: {rate / 1e9:.0f} GFLOP/s (benchmarks/common.py matmul_rate)")
    print_cost_header("task")
    for task, flags in COST.items():
        learning_starts = int(flags[flags.index("--learning-starts") + 1])
        total = learning_starts + (args.cost_steps if "MiniGrid" in task else args.cost_steps // 2)
        member_flops = None
        if "MiniGrid" in task:  # the floor is the MLP's: a convolution's rate is not a matrix product's
            member_flops = member_flops_per_step(R, flags)
            task = task.replace("batch 256", f"{member_flops / 1e9:.2f} GFLOP")

        def run(script, n, flags=flags, total=total, learning_starts=learning_starts):
            return script_sps(script, flags + ["--num-members", str(n), "--total-timesteps", str(total)],
                              learning_starts)
        print_cost_table(task, run, {"": R, **({"before": before} if before else {})}, args.rounds, member_flops, rate)
    print_cost_legend(" (batch 256)")
    if args.memory:
        grown, held, twice, add_us = buffer_memory(100_000, device)
        print(f"# Atari replay buffer, 1e5 transitions: resident memory grew {grown:.0f} MiB (tensors {held:.0f} MiB; "
              f"storing obs and next_obs stacks would take {twice:.0f} MiB); add() {add_us:.0f} us per transition")


if __name__ == "__main__":
    main()
