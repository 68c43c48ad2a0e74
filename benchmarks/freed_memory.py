"""What keep_freed_memory (every script, at a run's start) saves: the same N = 2 run with it and without it, each in
a fresh process (glibc's thresholds are process-wide and stay set), in alternating order: steps per second after
learning starts (the script's progress.csv), minor page faults and system CPU seconds of the whole process.

    python benchmarks/freed_memory.py              # about 5 minutes on 2 CPU cores
"""
import argparse
import os
import resource
import statistics
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
TASKS = {  # N = 2, the throughput benchmarks' settings
    "rde_dqn MiniGrid-FourRooms-v0": ("rde_dqn", ["--env", "MiniGrid-FourRooms-v0", "--total-timesteps", "2200"]),
    "rde_wcsac HalfCheetahSpeedLimit": ("rde_wcsac", ["--env", "HalfCheetahSpeedLimit", "--total-timesteps", "2000"]),
    "rde_sac cheetah-run": ("rde_sac", ["--env", "cheetah-run", "--hidden-size", "256", "--batch-size", "256",
                                        "--total-timesteps", "2000"])}
COMMON = ["--num-members", "2", "--reset-interval", "0", "--learning-starts", "1000", "--eval-interval", "10000000"]


def child(task, keep):
    """In this (fresh) process: one run of `task`, keep_freed_memory on or off; prints sps, faults, system s."""
    sys.path[:0] = [os.path.dirname(HERE), HERE]
    import importlib
    import tempfile
    from common import progress_sps
    name, flags = TASKS[task]
    module = importlib.import_module(name)
    if not keep:
        module.keep_freed_memory = lambda: False
    run_dir = os.path.join(tempfile.mkdtemp(prefix="freed_memory_"), "run")
    module.main([*flags, *COMMON, "--no-progress-bar", "--log-dir", run_dir, "--eval-episodes", "1"])
    sps = progress_sps(run_dir, 1000)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(sps, usage.ru_minflt, usage.ru_stime)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--child", nargs=2, metavar=("TASK", "KEEP"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args.child[0], args.child[1] == "on")
    sys.path[:0] = [HERE]
    import torch
    from common import machine_line, rounds_table, run_python
    print(f"# keep_freed_memory on and off, N = 2, a fresh process each: {machine_line(torch.device('cpu'))}")
    print(f"{'task':<34} {'':>4} {'SPS':>7} {'minor faults':>13} {'system s':>9}   SPS by round")
    for task in TASKS:
        def run(keep, task=task):
            return [float(v) for v in run_python(__file__, "--child", task, keep).split()[-3:]]
        out = rounds_table(run, ["off", "on"], args.rounds)
        for keep, rows in out.items():
            sps, faults, system = (statistics.median(col) for col in zip(*rows))
            print(f"{task:<34} {keep:>4} {sps:>7.1f} {faults:>13.0f} {system:>9.2f}   "
                  + " ".join(f"{row[0]:.1f}" for row in rows), flush=True)


if __name__ == "__main__":
    main()
