"""rde_dqn.py's own loop, this checkout's against an earlier one's, in benchmarks/common.py rounds_table's order
(reversed every other round): steps per second after learning starts on CartPole-v1 (N = 1, throughput_dqn.py's
settings), on MiniGrid-FourRooms-v0 (Table 8's MLP and RMSprop, N = 1 and 2) and on Breakout (the Nature CNN, N = 2
and 1; --tasks picks). Shorter than throughput_dqn.py --before, for a change's effect on these loops alone.

    git worktree add /tmp/before_wt COMMIT && python benchmarks/ab_dqn.py --before /tmp/before_wt --rounds 4
    python benchmarks/ab_dqn.py --before /tmp/before_wt --tasks "Breakout N=2" "Breakout N=1"
"""
import argparse
import os
import statistics
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_dqn as R  # noqa: E402
from common import machine_line, rounds_table, script_from, script_sps  # noqa: E402
from throughput_dqn import CARTPOLE, COST  # noqa: E402

MINIGRID, BREAKOUT = COST["MiniGrid-FourRooms-v0 (MLP 256, batch 256)"], COST["ALE/Breakout-v5 (Nature CNN, batch 32)"]
TASKS = {  # flags, learning starts (from the flags)
    "CartPole N=1": (CARTPOLE + ["--total-timesteps", "4000"], 1000),
    "MiniGrid N=2": (MINIGRID + ["--num-members", "2", "--total-timesteps", "2200"], 1000),
    "MiniGrid N=1": (MINIGRID + ["--num-members", "1", "--total-timesteps", "2200"], 1000),
    "Breakout N=2": (BREAKOUT + ["--num-members", "2", "--total-timesteps", "1500"], 500),
    "Breakout N=1": (BREAKOUT + ["--num-members", "1", "--total-timesteps", "1500"], 500)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", metavar="DIR", required=True, help="a checkout of an earlier commit")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS)[:3], metavar="TASK",
                   help=f"of {', '.join(TASKS)} (default: the first three)")
    args = p.parse_args(argv)
    versions = {"after": R, "before": script_from(args.before, "rde_dqn")}
    print(f"# rde_dqn.py, this checkout (after) against {args.before} (before): {machine_line(torch.device('cpu'))}")
    sps = rounds_table(lambda key: script_sps(versions[key[1]], *TASKS[key[0]]),
                       [(task, v) for task in args.tasks for v in versions], args.rounds)
    print(f"{'task':<14} {'before SPS':>10} {'after SPS':>10} {'after/before':>13}   by round")
    for task in args.tasks:
        a, b = sps[(task, "after")], sps[(task, "before")]
        by_round = " ".join(f"{x / y:.2f}" for x, y in zip(a, b))
        print(f"{task:<14} {statistics.median(b):>10.1f} {statistics.median(a):>10.1f} "
              f"{statistics.median(a) / statistics.median(b):>13.2f}   {by_round}")


if __name__ == "__main__":
    main()
