"""What the throughput benchmarks share: a script's own steps per second, read from the run it writes; the least
that one more member can cost on this machine (its matrix products' FLOPs at the fastest rate the machine
multiplies matrices); and the line that says on which machine and day a table was measured."""
import csv
import datetime
import importlib.util
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import torch
from torch.utils.flop_counter import FlopCounterMode


def script_sps(module, argv, learning_starts):
    """Runs the script `module` (its file, so another checkout's too) with `argv` in a fresh process, as a user runs
    it: its whole training loop (acting, storing, updating, logging) into a fresh folder, with nothing carried over
    from the runs before (threads, glibc's thresholds, heap). Returns progress_sps of its run."""
    run_dir = os.path.join(tempfile.mkdtemp(prefix="throughput_"), "run")
    run_python(module.__file__, *argv, "--no-progress-bar", "--log-dir", run_dir, "--eval-episodes", "1")
    return progress_sps(run_dir, learning_starts)


def run_python(*argv, env=None):
    """Runs `python *argv` in a fresh process (with `env`, else this one's environment) and returns what it printed.
    A failed run ends the benchmark with one line: the command, its exit status and the last line it wrote to stderr
    (a script's own error line)."""
    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env)
    if done.returncode:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"{' '.join(argv)} exited {done.returncode}: {last}")
    return done.stdout


def progress_sps(run_dir, learning_starts):
    """A run's environment steps per second over the episodes wholly after learning starts, from the SPS column of
    its progress.csv (which leaves evaluation time out)."""
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["global_step"]) - int(r["episodic_length"]) >= learning_starts]
    if not rows:
        raise RuntimeError(f"no episode ended after learning started in {run_dir}: run longer")
    return sum(int(r["episodic_length"]) for r in rows) / sum(int(r["episodic_length"]) / float(r["SPS"])
                                                               for r in rows)


def script_from(folder, name):
    """The script `name` (e.g. "rde_dqn") of another checkout `folder` (a worktree of an earlier commit: git
    worktree add DIR COMMIT) as a module of its own: script_sps runs its file, ab_update.py and step_parts.py its
    functions."""
    path = os.path.join(folder, f"{name}.py")
    if not os.path.isfile(path):
        raise SystemExit(f"--before: no {name}.py in {folder}")
    spec = importlib.util.spec_from_file_location(f"before_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def print_ratios(sps, a, b):
    """One line of a / b per round of rounds_table's {name: [sps]} and the ratio of their medians."""
    ratios = " ".join(f"{x / y:.2f}" for x, y in zip(sps[a], sps[b]))
    print(f"# {a}/{b} by round: {ratios}; of the medians: "
          f"{statistics.median(sps[a]) / statistics.median(sps[b]):.2f}", flush=True)


def machine_line(device):
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    gpu = f", {torch.cuda.get_device_name()}" if device.type == "cuda" else ""
    return (f"{datetime.date.today()}, {cpu}{gpu}, {os.cpu_count()} CPUs, torch {torch.__version__} with "
            f"{torch.get_num_threads()} threads, device {device}")


def rounds_table(measure, names, rounds):
    """Measures each of `names` once per round, interleaved and in reverse order every other round (a, b, c,
    c, b, a, ...), so that a machine that speeds up or slows down during the run affects all alike, and none is
    always measured first. Returns {name: [sps of each round]}."""
    out = {name: [] for name in names}
    for i in range(rounds):
        for name in names if i % 2 == 0 else names[::-1]:
            out[name].append(measure(name))
    return out


def step_timer(step, calls):
    """A function timing `step()`: the median seconds of `calls` calls; it is called once here, as a warm-up."""
    def seconds():
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            step()
            times.append(time.perf_counter() - start)
        return statistics.median(times)
    seconds()
    return seconds


def print_against_plain(sps, ours):
    """The table of `ours` against the plain-torch loop ("plain") from rounds_table's {name: [sps]}: steps per
    second of each round, their ratio, and the medians."""
    print(f"{'round':>5} {'plain SPS':>10} {ours + ' SPS':>12} {ours + '/plain':>14}")
    for i, (a, b) in enumerate(zip(sps["plain"], sps[ours]), start=1):
        print(f"{i:>5} {a:>10.1f} {b:>12.1f} {b / a:>14.2f}", flush=True)
    ratios = [b / a for a, b in zip(sps["plain"], sps[ours])]
    print(f"{'median':>5} {statistics.median(sps['plain']):>10.1f} {statistics.median(sps[ours]):>12.1f} "
          f"{statistics.median(ratios):>14.2f}   (target >= 1)", flush=True)


def flops_per_step(module, argv, learning_starts=300, steps=20):
    """FLOPs of the matrix products (and convolutions) of one environment step after learning starts, counted by
    torch's FlopCounterMode over the script's own main() with `argv` and --learning-starts `learning_starts` (which
    overrides any in argv): two runs that differ by `steps` learning steps, so that set-up, random steps and the
    final evaluation cancel."""
    def total(n):
        with FlopCounterMode(display=False) as counter:
            module.main([*argv, "--learning-starts", str(learning_starts), "--total-timesteps", str(n),
                         "--no-progress-bar", "--eval-episodes", "1",
                         "--log-dir", os.path.join(tempfile.mkdtemp(prefix="flops_"), "run")])
        return counter.get_total_flops()
    return (total(learning_starts + 2 * steps) - total(learning_starts + steps)) / steps


def member_flops_per_step(module, argv):
    """One member's share of flops_per_step: N = 2's count less N = 1's."""
    return (flops_per_step(module, [*argv, "--num-members", "2"])
            - flops_per_step(module, [*argv, "--num-members", "1"]))


def matmul_rate(hidden, batch, tries=30):
    """The fastest this machine multiplies matrices of a hidden layer's sizes, in FLOP/s: [rows, hidden] by
    [hidden, hidden] with rows `batch` and 2 * `batch`, as one product (mm) or 1, 2 and 4 at once (bmm), the best
    of `tries` timings each. A member's products are of these sizes or smaller and thinner (the first and last
    layers, the transposed products of backward), which run no faster, so their FLOPs over this rate is the
    least time they take."""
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


def print_cost_header(first):
    print(f"{first:<52} {'round':>5} {'N=1 SPS':>8} {'N=2 SPS':>8} {'N2/N1':>6} {'floor':>6} {'member ms':>9}")


def print_cost_legend(batch=""):
    print(f"# N2/N1: time per env step of N = 2 over N = 1. GFLOP: one member's matrix products per env step{batch}\n"
          "# (FlopCounterMode). floor: 1 + those FLOPs at the fastest rate over the N = 1 step's time, the N2/N1 of a\n"
          "# second member that cost its matrix products at that rate and nothing else. member ms: an N = 2 step's\n"
          "# time less an N = 1 step's (what the second member adds), in ms; it moves less than N2/N1 when N = 1's\n"
          "# fixed costs change")


def print_cost_table(name, run, scripts, rounds, member_flops=None, rate=None):
    """N = 2 against N = 1 for each of `scripts` ({label: module}; label "" for this checkout's, "before" for
    --before's), all in the same rounds: run(module, n) gives steps per second; a print_cost_rows block each, its
    label after the name."""
    keys = [(label, n) for label in scripts for n in (1, 2)]
    sps = rounds_table(lambda key: run(scripts[key[0]], key[1]), keys, rounds)
    for label in scripts:
        print_cost_rows(f"{name} {label}".rstrip(), {n: sps[(label, n)] for n in (1, 2)}, member_flops, rate)


def print_cost_rows(name, sps, member_flops=None, rate=None):
    """The rows of one task in an N = 2 against N = 1 table, from rounds_table's {1: [sps], 2: [sps]}: steps per
    second of each round and their medians, the time ratio N2/N1, and (given one member's matrix-product FLOPs per
    step and the machine's fastest `rate`) its floor 1 + (member_flops / rate) / (an N = 1 step's time): the N2/N1
    of a second member that cost its matrix products at that rate and nothing else."""
    floors = [1 + member_flops / rate * a if member_flops else None for a in sps[1]]
    extra = [1e3 / b - 1e3 / a for a, b in zip(sps[1], sps[2])]  # ms per env step the second member adds

    def cell(x):
        return f"{x:>6.2f}" if x is not None else f"{'-':>6}"
    for i, (a, b, floor, ms) in enumerate(zip(sps[1], sps[2], floors, extra), start=1):
        print(f"{name:<52} {i:>5} {a:>8.1f} {b:>8.1f} {a / b:>6.2f} {cell(floor)} {ms:>9.2f}", flush=True)
    median_floor = statistics.median(floors) if member_flops else None
    print(f"{name:<52} {'median':>5} {statistics.median(sps[1]):>8.1f} {statistics.median(sps[2]):>8.1f} "
          f"{statistics.median([a / b for a, b in zip(sps[1], sps[2])]):>6.2f} {cell(median_floor)} "
          f"{statistics.median(extra):>9.2f}", flush=True)
