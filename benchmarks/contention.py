"""A run beside other work: rde_sac.py's whole-process wall time on a quiet machine and beside one busy process that
this benchmark starts itself (a Python loop that never sleeps), for the default thread choice (--threads 0: the
cores other processes leave free, rde_sac.Threads), torch's own default (one thread per core: --threads = cores)
and OMP_NUM_THREADS=1. Settings alternate round by round; the machine and date are printed first.

    python benchmarks/contention.py               # about 10 minutes on 2 CPU cores
    python benchmarks/contention.py --rounds 1
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import torch  # noqa: E402
from common import machine_line, run_python  # noqa: E402

# The run of issue 21 (Pendulum-v1, 2 x 256 units, batch 256, 1000 random steps then 1500 learning steps).
RUN = ["--env", "Pendulum-v1", "--total-timesteps", "2500", "--learning-starts", "1000", "--hidden-size", "256",
       "--batch-size", "256", "--reset-interval", "6000", "--eval-interval", "100000", "--eval-episodes", "1",
       "--checkpoint-interval", "0", "--no-progress-bar"]
CORES = len(os.sched_getaffinity(0))
SETTINGS = {"default (--threads 0)": ([], {}), f"torch's default (--threads {CORES})": (["--threads", str(CORES)], {}),
            "OMP_NUM_THREADS=1": ([], {"OMP_NUM_THREADS": "1"})}


def wall_seconds(flags, env_extra):
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    env.update(env_extra)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.time()
        script = os.path.join(os.path.dirname(HERE), "rde_sac.py")
        run_python(script, *RUN, *flags, "--log-dir", os.path.join(tmp, "run"), env=env)
        return time.time() - start


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2, help="rounds of the side-by-side measurements")
    args = p.parse_args(argv)
    print(f"# rde_sac.py beside other work: {machine_line(torch.device('cpu'))}", flush=True)
    print("# " + " ".join(["rde_sac.py", *RUN]))
    times = {(name, load): [] for name in SETTINGS for load in ("quiet", "busy")}
    for _ in range(args.rounds):
        for load in ("quiet", "busy"):
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
            try:
                for name, (flags, env) in SETTINGS.items():
                    times[name, load].append(wall_seconds(flags, env))
                    print(f"# {name}, {load}: {times[name, load][-1]:.1f} s", flush=True)
            finally:
                if busy:
                    busy.kill()
                    busy.wait()
    print(f"\n{'setting':<28} {'quiet (s)':>14} {'one busy process (s)':>22} {'busy/quiet':>10}")
    for name in SETTINGS:
        quiet, loaded = times[name, "quiet"], times[name, "busy"]
        print(f"{name:<28} {', '.join(f'{t:.1f}' for t in quiet):>14} {', '.join(f'{t:.1f}' for t in loaded):>22} "
              f"{statistics.median(loaded) / statistics.median(quiet):>10.2f}")
    default, torch_default = statistics.median(times["default (--threads 0)", "quiet"]), statistics.median(
        times[f"torch's default (--threads {CORES})", "quiet"])
    print(f"\nquiet: default / torch's default = {default / torch_default:.2f} (target <= 1.10); "
          f"busy / quiet of the default: target <= 1.6")


if __name__ == "__main__":
    main()
