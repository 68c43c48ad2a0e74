"""A run beside other work: rde_sac.py's whole-process wall time alone (quiet), beside one busy process this benchmark
starts (a Python loop), and as one of two runs started together (seeds 1 and 2; the slower's time), for --threads 0
(the default: fit_threads takes the cores other processes leave free), torch's own --threads <cores>, OMP_NUM_THREADS=1.

    python benchmarks/contention.py               # about 15 minutes on 2 CPU cores
    python benchmarks/contention.py --rounds 1
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import torch  # noqa: E402
from common import machine_line, run_python  # noqa: E402

# The run of issue 21 (Pendulum-v1, 2 x 256 units, batch 256, 1000 random steps then 1500 learning steps).
RUN = ["--env", "Pendulum-v1", "--total-timesteps", "2500", "--learning-starts", "1000", "--hidden-size", "256",
       "--batch-size", "256", "--reset-interval", "6000", "--eval-interval", "100000", "--eval-episodes", "1",
       "--checkpoint-interval", "0", "--no-progress-bar"]
CORES = len(os.sched_getaffinity(0))
SETTINGS = {"default (--threads 0)": ([], {}), f"torch's default (--threads {CORES})": (["--threads", str(CORES)], {}),
            "OMP_NUM_THREADS=1": ([], {"OMP_NUM_THREADS": "1"})}
LOADS = {"quiet": 1, "busy": 1, "together": 2}  # how many runs start at once


def wall_seconds(flags, env_extra, runs):
    """The wall seconds of each of `runs` rde_sac.py runs started at the same moment, seeds 1, 2, ..."""
    env = {**{k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}, **env_extra}
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(runs) as pool:
        start = time.time()

        def seconds(seed):
            run_python(os.path.join(os.path.dirname(HERE), "rde_sac.py"), *RUN, *flags, "--seed", str(seed),
                       "--log-dir", os.path.join(tmp, str(seed)), env=env)
            return time.time() - start
        return list(pool.map(seconds, range(1, runs + 1)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2, help="rounds of the measurements")
    args = p.parse_args(argv)
    print(f"# rde_sac.py beside other work: {machine_line(torch.device('cpu'))}\n# rde_sac.py {' '.join(RUN)}")
    times = {(name, load): [] for name in SETTINGS for load in LOADS}  # the slower run's seconds, round by round
    for _ in range(args.rounds):
        for load, runs in LOADS.items():
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
            try:
                for name, (flags, env) in SETTINGS.items():
                    seconds = wall_seconds(flags, env, runs)
                    times[name, load].append(max(seconds))
                    print(f"# {name}, {load}: {', '.join(f'{t:.1f}' for t in seconds)} s", flush=True)
            finally:
                if busy:
                    busy.kill()
    print(f"\n{'setting':<30} {'quiet (s)':>14} {'one busy process (s)':>22} {'busy/quiet':>10} "
          f"{'two together (s)':>18} {'together/quiet':>14}")
    for name in SETTINGS:
        quiet, busy, together = (", ".join(f"{t:.1f}" for t in times[name, load]) for load in LOADS)
        median = {load: statistics.median(times[name, load]) for load in LOADS}
        print(f"{name:<30} {quiet:>14} {busy:>22} {median['busy'] / median['quiet']:>10.2f} {together:>18} "
              f"{median['together'] / median['quiet']:>14.2f}")
    default, torch_default = (statistics.median(times[name, "quiet"]) for name in list(SETTINGS)[:2])
    print(f"\ntargets: beside one busy process <= 1.7 x quiet, two runs together <= 1.5 x one alone (the default); "
          f"quiet, default / torch's default = {default / torch_default:.2f} (target <= 1.10)")


if __name__ == "__main__":
    main()
