"""The prepared GPU check: each script for a few thousand steps at N = 1 and N = 2 on CUDA, one N = 2 run of each killed
with SIGKILL after its first checkpoint and continued with --resume (its optimizer state, loaded on the CPU, must come
back to the GPU); one table: steps/s after learning starts, N2/N1, and what the resumed run wrote against the other.

    bash benchmarks/gpu_check.sh                     # on a CUDA machine (installs carried wheels if needed)
    python benchmarks/gpu_check.py --device cpu --quick   # a dry run of the same commands here, on the CPU
"""
import argparse
import csv
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import torch
from common import machine_line, progress_sps

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# script, task, network, flags: Table 4's networks for SAC (1024 units, batch 1024), Table 9's for WCSAC, a 256-unit
# MLP for DQN and Atari's Nature CNN where ale-py is installed; learning starts after 1000 random steps.
CHECKS = [("rde_sac", "Pendulum-v1", "MLP 1024", ["--hidden-size", "1024", "--batch-size", "1024"]),
          ("rde_dqn", "CartPole-v1", "MLP 256", ["--hidden-size", "256", "--batch-size", "256",
                                                 "--exploration-steps", "2000"]),
          ("rde_dqn", "Breakout", "NatureCNN", ["--batch-size", "32"]),
          ("rde_wcsac", "PendulumSpeedLimit", "MLP 256", [])]


def read(run_dir, name, keys=None):
    """The rows of one log, without the wall-clock SPS; with `keys`, only those columns."""
    with open(os.path.join(run_dir, name), newline="") as f:
        return [{k: v for k, v in r.items() if k != "SPS" and (keys is None or k in keys)} for r in csv.DictReader(f)]


def killed_and_resumed(argv, run_dir):
    """Runs argv, kills it (SIGKILL) once its first checkpoint exists, resumes it; returns the resume's exit code."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not os.path.exists(os.path.join(run_dir, "checkpoint.pt")) and proc.poll() is None:
        time.sleep(0.1)
    proc.kill()  # SIGKILL
    proc.wait()
    resume = subprocess.run([*argv[:2], "--resume", run_dir, "--no-progress-bar", argv[-1]], capture_output=True,
                            text=True)  # argv[-1]: --cuda or --no-cuda
    if resume.returncode:
        print(f"# resume of {run_dir} failed: {resume.stderr.strip()[-500:]}", flush=True)
    return resume.returncode


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    p.add_argument("--steps", type=int, default=3000, help="env steps of each run after the 1000 random ones")
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks of the table (default: all)")
    p.add_argument("--quick", action="store_true",
                   help="600 steps after 200 random ones, 32-unit networks, batch 16: a dry run of the commands")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("no CUDA device here; --device cpu runs the same commands on the CPU")
    atari = importlib.util.find_spec("ale_py") is not None  # the Atari row needs it
    if not atari:
        print("# ale-py is not installed: the Atari (Breakout) row is left out", flush=True)
    checks = [c for c in CHECKS if (args.tasks is None or c[1] in args.tasks) and (atari or c[1] != "Breakout")]
    learning_starts = 200 if args.quick else 1000
    total = learning_starts + (600 if args.quick else args.steps)
    print(f"# gpu_check: {machine_line(torch.device(args.device))}; {total - learning_starts} steps after "
          f"{learning_starts} random steps, RR 1", flush=True)
    print(f"{'script':<10} {'task':<20} {'network':<16} {'N=1 SPS':>8} {'N=2 SPS':>8} {'N2/N1':>6} {'resume':>22}")

    def command(script, task, flags, members, run_dir):
        return [sys.executable, os.path.join(ROOT, f"{script}.py"), "--env", task, *flags, "--num-members",
                str(members), "--total-timesteps", str(total), "--learning-starts", str(learning_starts),
                "--eval-interval", str(total), "--eval-episodes", "1", "--checkpoint-interval", str(total // 2),
                "--no-progress-bar", "--log-dir", run_dir, "--cuda" if args.device == "cuda" else "--no-cuda"]
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as work:
        for script, task, net, flags in checks:
            if args.quick:  # small networks; the CNN keeps its size
                flags, net = [*flags, "--hidden-size", "32", "--batch-size", "16"], "MLP 32" if "MLP" in net else net
            sps = {}
            whole, cut = os.path.join(work, f"{script}_{task}_2"), os.path.join(work, f"{script}_{task}_2_killed")
            for members in (1, 2):
                run_dir = os.path.join(work, f"{script}_{task}_{members}")
                r = subprocess.run(command(script, task, flags, members, run_dir), capture_output=True, text=True)
                if r.returncode:
                    print(f"# {script} {task} N={members} failed: {r.stderr.strip()[-500:]}", flush=True)
                sps[members] = float("nan") if r.returncode else progress_sps(run_dir, learning_starts)
            rc = killed_and_resumed(command(script, task, flags, 2, cut), cut)
            if rc:
                resume = f"FAILED ({rc})"
            elif all(read(cut, n) == read(whole, n) for n in ["progress.csv", "evals.csv", "resets.csv"]):
                resume = "identical logs"
            elif read(cut, "resets.csv") == read(whole, "resets.csv") and \
                    read(cut, "evals.csv", ["global_step"]) == read(whole, "evals.csv", ["global_step"]):
                resume = "same schedule"  # the values differ: nondeterministic kernels
            else:
                resume = "schedule differs"
            print(f"{script:<10} {task:<20} {net:<16} {sps[1]:>8.1f} {sps[2]:>8.1f} {sps[1] / sps[2]:>6.2f} "
                  f"{resume:>22}", flush=True)
    print("# N2/N1: time per env step of N = 2 over N = 1. resume: what the N = 2 run killed after its checkpoint and "
          "resumed wrote, against the uninterrupted run's logs")


if __name__ == "__main__":
    main()
