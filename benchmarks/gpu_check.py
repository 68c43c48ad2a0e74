"""The prepared GPU check: each script for a few thousand steps at N = 1 and N = 2 on CUDA, one N = 2 run of each
killed with SIGKILL after its first checkpoint and continued with --resume (the optimizer state, loaded on the
CPU, must come back to the GPU), then one table: steps/s after learning starts (from the runs' own progress.csv),
the N = 2 / N = 1 cost, and whether the resumed run finished with the uninterrupted run's resets and evaluations.

    bash benchmarks/gpu_check.sh                     # on a CUDA machine (installs carried wheels if needed)
    python benchmarks/gpu_check.py --device cpu --quick   # a dry run of the same commands here, on the CPU
"""
import argparse
import csv
import datetime
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# script, task, flags: Table 4's networks for SAC (1024 units, batch 1024), Table 9's for WCSAC, a 256-unit MLP
# for DQN and Atari's Nature CNN where ale-py is installed; learning starts after 1000 random steps.
CHECKS = [
    ("rde_sac", "Pendulum-v1", ["--hidden-size", "1024", "--batch-size", "1024"]),
    ("rde_dqn", "CartPole-v1", ["--hidden-size", "256", "--batch-size", "256", "--exploration-steps", "2000"]),
    ("rde_dqn", "Breakout", ["--batch-size", "32"]),
    ("rde_wcsac", "PendulumSpeedLimit", []),
]


def steps_per_second(run_dir, learning_starts):
    """Env steps per second over the episodes wholly after learning starts, from progress.csv's SPS (the scripts
    leave evaluation time out of it)."""
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f)
                if int(r["global_step"]) - int(r["episodic_length"]) >= learning_starts and float(r["SPS"]) > 0]
    steps = sum(int(r["episodic_length"]) for r in rows)
    return steps / sum(int(r["episodic_length"]) / float(r["SPS"]) for r in rows) if rows else float("nan")


def read(run_dir, name, keys=None):
    """The rows of one log, without the wall-clock SPS; with `keys`, only those columns."""
    with open(os.path.join(run_dir, name), newline="") as f:
        return [{k: v for k, v in r.items() if k != "SPS" and (keys is None or k in keys)} for r in csv.DictReader(f)]


def command(script, task, flags, members, total, learning_starts, run_dir, device):
    return [sys.executable, os.path.join(ROOT, f"{script}.py"), "--env", task, *flags, "--num-members", str(members),
            "--total-timesteps", str(total), "--learning-starts", str(learning_starts), "--eval-interval", str(total),
            "--eval-episodes", "1", "--checkpoint-interval", str(total // 2), "--no-progress-bar", "--log-dir",
            run_dir, *(["--cuda"] if device == "cuda" else ["--no-cuda"])]


def killed_and_resumed(argv, run_dir, timeout=1200):
    """Runs argv, kills it (SIGKILL) once its first checkpoint exists, resumes it; returns the resume's exit code."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout
    while not os.path.exists(os.path.join(run_dir, "checkpoint.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resume = subprocess.run([argv[0], argv[1], "--resume", run_dir, "--no-progress-bar"] +
                            (["--cuda"] if "--cuda" in argv else ["--no-cuda"]), capture_output=True, text=True)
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
    import torch
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("no CUDA device here; --device cpu runs the same commands on the CPU")
    try:
        import ale_py  # noqa: F401  (the Atari row needs it)
        checks = CHECKS
    except ImportError:
        checks = [c for c in CHECKS if c[1] != "Breakout"]
        print("# ale-py is not installed: the Atari (Breakout) row is left out", flush=True)
    checks = [c for c in checks if args.tasks is None or c[1] in args.tasks]
    learning_starts = 200 if args.quick else 1000
    total = learning_starts + (600 if args.quick else args.steps)
    name = torch.cuda.get_device_name() if args.device == "cuda" else platform.processor() or "cpu"
    print(f"# gpu_check on {args.device} ({name}), torch {torch.__version__}, {datetime.date.today()}, "
          f"{total - learning_starts} steps after {learning_starts} random steps, RR 1", flush=True)
    print(f"{'script':<10} {'task':<20} {'network':<16} {'N=1 SPS':>8} {'N=2 SPS':>8} {'N2/N1':>6} {'resume':>22}",
          flush=True)
    work = tempfile.mkdtemp(prefix="gpu_check_")
    try:
        for script, task, flags in checks:
            if args.quick:
                flags = [*flags, "--hidden-size", "32", "--batch-size", "16"]
            sps = {}
            for members in (1, 2):
                run_dir = os.path.join(work, f"{script}_{task}_{members}")
                r = subprocess.run(command(script, task, flags, members, total, learning_starts, run_dir, args.device),
                                   capture_output=True, text=True)
                if r.returncode:
                    print(f"# {script} {task} N={members} failed: {r.stderr.strip()[-500:]}", flush=True)
                    sps[members] = float("nan")
                    continue
                sps[members] = steps_per_second(run_dir, learning_starts)
            whole, cut = os.path.join(work, f"{script}_{task}_2"), os.path.join(work, f"{script}_{task}_2_killed")
            rc = killed_and_resumed(command(script, task, flags, 2, total, learning_starts, cut, args.device), cut)
            logs = ["progress.csv", "evals.csv", "resets.csv"]
            if rc:
                resume = f"FAILED ({rc})"
            elif all(read(cut, n) == read(whole, n) for n in logs):
                resume = "identical logs"
            elif read(cut, "resets.csv") == read(whole, "resets.csv") and \
                    read(cut, "evals.csv", ["global_step"]) == read(whole, "evals.csv", ["global_step"]):
                resume = "same schedule"  # the values differ: nondeterministic kernels
            else:
                resume = "schedule differs"
            hidden = [value for flag, value in zip(flags, flags[1:]) if flag == "--hidden-size"]  # argparse: the last
            net = "NatureCNN" if task == "Breakout" else f"MLP {hidden[-1] if hidden else 256}"
            print(f"{script:<10} {task:<20} {net:<16} {sps[1]:>8.1f} {sps[2]:>8.1f} {sps[1] / sps[2]:>6.2f} "
                  f"{resume:>22}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print("# N2/N1: time per env step of N = 2 over N = 1. resume: the N = 2 run killed after its checkpoint and "
          "resumed wrote the uninterrupted run's logs (identical), or its resets and evaluation steps with other "
          "values (same schedule: nondeterministic kernels)", flush=True)


if __name__ == "__main__":
    main()
