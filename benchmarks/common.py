"""What the benchmarks share: a script run as a user runs it, settings measured in alternating rounds, the N = 2
against N = 1 table with its floor (the least a second member can cost here: docs/speed.md), the machine's line."""
import contextlib
import csv
import datetime
import importlib.util
import io
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time

import torch
from torch.utils.flop_counter import FlopCounterMode


def run_python(*argv, env=None):
    """`python *argv` in a fresh process (environment `env`, else this one's): what it printed; a failed run ends the
    benchmark with one line, the command, its exit status and its last line on stderr."""
    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env)
    if done.returncode:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"{' '.join(argv)} exited {done.returncode}: {last}")
    return done.stdout


def script_sps(module, argv, learning_starts):
    """progress_sps of the script `module` (its file) run with `argv` as a user runs it: a fresh process and folder."""
    run_dir = os.path.join(tempfile.mkdtemp(prefix="throughput_"), "run")
    run_python(module.__file__, *argv, "--no-progress-bar", "--log-dir", run_dir, "--eval-episodes", "1")
    return progress_sps(run_dir, learning_starts)


def progress_sps(run_dir, learning_starts):
    """A run's env steps per second over the episodes wholly after learning starts (its progress.csv's SPS)."""
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        rows = [(int(r["episodic_length"]), float(r["SPS"])) for r in csv.DictReader(f)
                if int(r["global_step"]) - int(r["episodic_length"]) >= learning_starts]
    if not rows:
        raise SystemExit(f"no episode ended after learning started in {run_dir}: run longer")
    return sum(n for n, _ in rows) / sum(n / sps for n, sps in rows)


def cleanrl_sps(checkout, python, script, learning_starts, steps, env_id, *flags):
    """Steps per second of CleanRL's own cleanrl/`script` (run by `python`) after learning starts: the steps between
    its first and last SPS line then (each counts from its start, one every 100 steps) over the time between them."""
    out = subprocess.run([python, os.path.join(checkout, "cleanrl", script), "--env-id", env_id, "--total-timesteps",
                          str(learning_starts + steps + 1), "--learning-starts", str(learning_starts), "--no-cuda",
                          *flags], cwd=tempfile.mkdtemp(prefix="cleanrl_"), env={**os.environ, "PYTHONPATH": checkout},
                         capture_output=True, text=True, check=True).stdout
    sps = [int(x) for x in re.findall(r"^SPS: (\d+)$", out, re.M)][-(steps // 100):]  # after learning starts
    first, last = learning_starts + steps - 100 * (len(sps) - 1), learning_starts + steps
    return (last - first) / (last / sps[-1] - first / sps[0])


def script_from(folder, name):
    """For --before: the script `name` of another checkout `folder` (`git worktree add DIR COMMIT`) as a module."""
    path = os.path.join(folder, f"{name}.py")
    if not os.path.isfile(path):
        raise SystemExit(f"--before: no {name}.py in {folder}")
    spec = importlib.util.spec_from_file_location(f"before_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def machine_line(device):
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())  # Linux
    gpu = f", {torch.cuda.get_device_name()}" if device.type == "cuda" else ""
    return (f"{datetime.date.today()}, {cpu}{gpu}, {os.cpu_count()} CPUs, torch {torch.__version__} with "
            f"{torch.get_num_threads()} threads, device {device}")


def rounds_table(measure, names, rounds):
    """{name: [measure(name) of each round]}, the order reversed every other round (a, b, c, c, b, a, ...): a machine
    that speeds up or slows down affects all alike, and none is always first."""
    out = {name: [] for name in names}
    for i in range(rounds):
        for name in names if i % 2 == 0 else names[::-1]:
            out[name].append(measure(name))
    return out


def print_against(sps, ours, other):
    """`ours` against `other` from rounds_table's {name: [sps]}: each round's rates and ratio, then the medians."""
    w = max(10, len(other) + 4), max(10, len(ours) + 4), max(10, len(ours) + len(other) + 1)  # the columns' widths
    print(f"{'round':>6} {other + ' SPS':>{w[0]}} {ours + ' SPS':>{w[1]}} {ours + '/' + other:>{w[2]}}")
    ratios = [b / a for a, b in zip(sps[other], sps[ours])]
    rows = [*zip(range(1, len(ratios) + 1), sps[other], sps[ours], ratios)]
    for i, a, b, ratio in rows + [("median", *map(statistics.median, (sps[other], sps[ours], ratios)))]:
        print(f"{i:>6} {a:>{w[0]}.1f} {b:>{w[1]}.1f} {ratio:>{w[2]}.2f}", flush=True)


def flops_per_step(module, argv, learning_starts=300, steps=20):
    """The matrix products' (and convolutions') FLOPs of one env step after learning starts: two runs of main() that
    differ by `steps` learning steps, at this process's thread count (else fit_threads would change it here)."""
    def total(n):
        with (FlopCounterMode(display=False) as counter, contextlib.redirect_stdout(io.StringIO()),
              contextlib.redirect_stderr(io.StringIO())):  # the runs' own log lines
            module.main([*argv, "--learning-starts", str(learning_starts), "--total-timesteps", str(n),
                         "--threads", str(torch.get_num_threads()), "--no-progress-bar", "--eval-episodes", "1",
                         "--log-dir", os.path.join(tempfile.mkdtemp(prefix="flops_"), "run")])
        return counter.get_total_flops()
    return (total(learning_starts + 2 * steps) - total(learning_starts + steps)) / steps


def matmul_rate(hidden, batch, tries=30):
    """The fastest this machine multiplies [rows, hidden] by [hidden, hidden] matrices (rows `batch` and 2 * `batch`,
    one product or 1, 2 and 4 at once), in FLOP/s: a member's products, of these sizes or thinner, run no faster."""
    best = 0.0
    for rows in (batch, 2 * batch):
        for stack in (None, 1, 2, 4):
            shape = () if stack is None else (stack,)
            x, w = torch.randn(*shape, rows, hidden), torch.randn(*shape, hidden, hidden)
            flops = 2 * rows * hidden * hidden * (stack or 1)
            for _ in range(5):
                x @ w
            for _ in range(tries):
                start = time.perf_counter()
                x @ w
                best = max(best, flops / (time.perf_counter() - start))
    return best


def print_cost_table(first, tasks, rounds, batch=""):
    """N = 2 against N = 1 for `tasks` (name, {label: script}, argv, learning_starts, floor): each script ("" this
    checkout's, "before" --before's) at N = 1 and 2 in the same rounds; the floor only for MLPs (floor True)."""
    rate = matmul_rate(256, 256)
    print(f"# the fastest matrix product here: {rate / 1e9:.0f} GFLOP/s (benchmarks/common.py matmul_rate)")
    print(f"{first:<52} {'round':>5} {'N=1 SPS':>8} {'N=2 SPS':>8} {'N2/N1':>6} {'floor':>6} {'member ms':>9}")
    for name, scripts, argv, learning_starts, floor in tasks:
        flops = {n: flops_per_step(scripts[""], [*argv, "--num-members", str(n)]) for n in (1, 2)} if floor else {}
        member_flops = flops[2] - flops[1] if floor else None  # one member's: N = 2's less N = 1's

        def run(key):  # key: (label, N)
            return script_sps(scripts[key[0]], [*argv, "--num-members", str(key[1])], learning_starts)
        sps = rounds_table(run, [(label, n) for label in scripts for n in (1, 2)], rounds)
        for label in scripts:
            title = f"{name} ({member_flops / 1e9:.2f} GFLOP) {label}" if floor else f"{name} {label}"
            print_cost_rows(title.rstrip(), {n: sps[label, n] for n in (1, 2)}, member_flops, rate)
    print(f"# N2/N1: time per env step of N = 2 over N = 1. GFLOP: one member's matrix products per env step{batch}\n"
          "# (FlopCounterMode). floor: 1 + those FLOPs at the fastest rate over the N = 1 step's time, the N2/N1 of a\n"
          "# second member costing its products at that rate and nothing else. member ms: an N = 2 step's time less\n"
          "# an N = 1 step's (what the second member adds; it moves less than N2/N1 when N = 1's fixed costs change)")


def print_cost_rows(name, sps, member_flops=None, rate=None):
    """One task's rows from rounds_table's {1: [sps], 2: [sps]}: rates, N2/N1, floor, member ms, then the medians."""
    ratios = [a / b for a, b in zip(sps[1], sps[2])]
    floors = [1 + member_flops / rate * a for a in sps[1]] if member_flops else [None] * len(ratios)
    extra = [1e3 / b - 1e3 / a for a, b in zip(sps[1], sps[2])]
    median = ("median", *map(statistics.median, (sps[1], sps[2], ratios)), member_flops and statistics.median(floors),
              statistics.median(extra))
    for i, a, b, ratio, floor, ms in [*zip(range(1, len(ratios) + 1), sps[1], sps[2], ratios, floors, extra), median]:
        floor = f"{floor:>6.2f}" if floor else f"{'-':>6}"
        print(f"{name:<52} {i:>5} {a:>8.1f} {b:>8.1f} {ratio:>6.2f} {floor} {ms:>9.2f}", flush=True)
