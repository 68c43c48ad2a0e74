"""rde_dqn.py's speed, side by side in one run: N = 1 against a plain-torch DQN loop of the same network, batch and
schedule (plain_loops.py); N = 2 over N = 1 on MiniGrid's 256-unit MLP (beside its floor, as in throughput.py) and
Atari's Nature CNN; the replay buffer's resident memory for 1e5 Atari transitions. Steps per second are the script's
own (progress.csv, evaluation left out), after learning starts; settings alternate round by round.

    python benchmarks/throughput_dqn.py              # about 8 minutes on 2 CPU cores
    python benchmarks/throughput_dqn.py --rounds 1
    python benchmarks/throughput_dqn.py --cleanrl DIR --cleanrl-python PY --before DIR
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_dqn as R  # noqa: E402
from common import (cleanrl_sps, machine_line, print_against, print_cost_table, rounds_table, script_from,  # noqa: E402
                    script_sps)
from plain_loops import plain_dqn  # noqa: E402

FLAGS = ["--reset-interval", "0", "--eval-interval", "10000000"]  # RR 1, no resets, no evaluation but the last
# CartPole-v1 with rde_dqn.py's classic-control defaults: 4 x 64 MLP, Adam 2.5e-4, batch 128, a hard target copy
# every 500 steps, 1000 random steps first.
CARTPOLE = ["--env", "CartPole-v1", "--num-members", "1", "--learning-starts", "1000", "--batch-size", "128", *FLAGS]
# N = 2 against N = 1: Table 8's MiniGrid MLP (256 units, batch 256, RMSprop) and Table 7's Atari Nature CNN (batch
# 32), learning after 1000 and 500 random steps, for --cost-steps and half as many steps.
COST = {"MiniGrid-FourRooms-v0, MLP 256": ("MiniGrid-FourRooms-v0", 1000, 1),
        "ALE/Breakout-v5, Nature CNN, batch 32": ("Breakout", 500, 0.5)}


def rss_mib():
    with open("/proc/self/status") as f:  # Linux: VmRSS, the resident set of this process
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def buffer_memory(n):
    """Fills an Atari buffer of `n` transitions (games of 2000 steps); returns the resident memory it took, its
    tensors' size, what storing obs and next_obs stacks would take (MiB), and microseconds per add()."""
    before, rb = rss_mib(), R.ReplayBuffer(n, (84, 84), torch.uint8, 4, "cpu")
    frames = np.random.default_rng(0).integers(0, 256, (64, 4, 84, 84), dtype=np.uint8)
    start = time.perf_counter()
    for t in range(n):
        rb.add(frames[t % 64], t % 6, 1.0, t % 2000 == 1999, frames[(t + 1) % 64], t % 2000 == 1999)
    add_us = (time.perf_counter() - start) / n * 1e6
    held = sum(getattr(rb, name).numel() * getattr(rb, name).element_size() for name in rb.TENSORS) / 2**20
    return rss_mib() - before, held, n * 2 * 4 * 84 * 84 / 2**20, add_us


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3000, help="CartPole steps after learning starts, per measurement")
    p.add_argument("--cost-steps", type=int, default=1200, help="MiniGrid steps after learning starts (Atari: half)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the side-by-side measurements")
    p.add_argument("--cleanrl", metavar="DIR", help="a checkout of github.com/vwxyzjn/cleanrl: its dqn.py and the "
                   "plain loop doing its work (120-84 MLP, MSE loss, no clipping) join the CartPole rounds")
    p.add_argument("--cleanrl-python", default=sys.executable, help="the Python to run CleanRL with")
    p.add_argument("--before", metavar="DIR", help="an earlier commit's checkout: its rde_dqn.py runs beside")
    args = p.parse_args(argv)
    before = script_from(args.before, "rde_dqn") if args.before else None
    total = ["--total-timesteps", str(1000 + args.steps)]
    print(f"# rde_dqn.py throughput: {machine_line(torch.device('cpu'))}", flush=True)

    def cartpole(name):
        if name == "plain":
            return plain_dqn(steps=args.steps)
        if name == "plain (CleanRL's work)":
            return plain_dqn(steps=args.steps, hidden_sizes=(120, 84), huber=False, max_grad_norm=None)
        if name == "CleanRL":
            return cleanrl_sps(args.cleanrl, args.cleanrl_python, "dqn.py", 1000, args.steps, "CartPole-v1",
                               "--batch-size", "128", "--train-frequency", "1", "--target-network-frequency", "500")
        return script_sps(before if name == "before" else R, CARTPOLE + total, 1000)
    names = (["plain", "rde_dqn"] + (["before"] if before else [])
             + (["plain (CleanRL's work)", "CleanRL"] if args.cleanrl else []))
    sps = rounds_table(cartpole, names, args.rounds)
    print(f"\n## N = 1 against a plain-torch DQN loop: CartPole-v1, 4 x 64 MLP, batch 128, RR 1, {args.steps} steps "
          "(target >= 1)")
    print_against(sps, "rde_dqn", "plain")
    if before:  # --before's rde_dqn.py, in the same rounds
        print_against(sps, "rde_dqn", "before")
    if args.cleanrl:  # raw steps per second, then each script against a plain loop doing its work
        print("\n## against CleanRL's dqn.py (same task, batch and schedule; its 120-84 MLP, MSE loss, no clipping)")
        print_against(sps, "rde_dqn", "CleanRL")
        print_against(sps, "CleanRL", "plain (CleanRL's work)")
    print("\n## N = 2 against N = 1 (RR 1; target: MLP <= 1.3, CNN <= 1.8)")
    scripts = {"": R, **({"before": before} if before else {})}
    tasks = [(name, scripts, ["--env", env, "--learning-starts", str(starts), *FLAGS, "--total-timesteps",
                              str(starts + int(share * args.cost_steps))], starts, env != "Breakout")
             for name, (env, starts, share) in COST.items()]
    print_cost_table("task", tasks, args.rounds, " (batch 256)")
    grown, held, twice, add_us = buffer_memory(100_000)
    print(f"# Atari replay buffer, 1e5 transitions: resident memory grew {grown:.0f} MiB (tensors {held:.0f} MiB; "
          f"storing obs and next_obs stacks would take {twice:.0f} MiB); add() {add_us:.0f} us per transition")


if __name__ == "__main__":
    main()
