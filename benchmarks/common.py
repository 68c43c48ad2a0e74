"""What the throughput benchmarks share: a script's own steps per second, read from the run it writes, and the
line that says on which machine and day a table was measured."""
import csv
import datetime
import os
import platform
import statistics
import tempfile

import torch


def script_sps(module, argv, learning_starts):
    """Runs `module.main(argv)` (the script's whole training loop: acting, storing, updating, logging) into a
    fresh folder and returns its environment steps per second over the episodes wholly after learning starts,
    from the SPS column of its progress.csv (which leaves evaluation time out)."""
    run_dir = os.path.join(tempfile.mkdtemp(prefix="throughput_"), "run")
    module.main([*argv, "--no-progress-bar", "--log-dir", run_dir, "--eval-episodes", "1"])
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["global_step"]) - int(r["episodic_length"]) >= learning_starts]
    if not rows:
        raise RuntimeError(f"no episode ended after learning started in {run_dir}: run longer")
    return sum(int(r["episodic_length"]) for r in rows) / sum(int(r["episodic_length"]) / float(r["SPS"])
                                                               for r in rows)


def machine_line(device):
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    gpu = f", {torch.cuda.get_device_name()}" if device.type == "cuda" else ""
    return (f"{datetime.date.today()}, {cpu}{gpu}, {os.cpu_count()} CPUs, torch {torch.__version__} with "
            f"{torch.get_num_threads()} threads, device {device}")


def rounds_table(measure, names, rounds):
    """Measures each of `names` once per round, interleaved (a, b, a, b, ...), so that a machine that speeds up
    or slows down during the run affects all alike. Returns {name: [sps of each round]}."""
    out = {name: [] for name in names}
    for _ in range(rounds):
        for name in names:
            out[name].append(measure(name))
    return out


def print_against_plain(sps, ours):
    """The table of `ours` against the plain-torch loop ("plain") from rounds_table's {name: [sps]}: steps per
    second of each round, their ratio, and the medians."""
    print(f"{'round':>5} {'plain SPS':>10} {ours + ' SPS':>12} {ours + '/plain':>14}")
    for i, (a, b) in enumerate(zip(sps["plain"], sps[ours]), start=1):
        print(f"{i:>5} {a:>10.1f} {b:>12.1f} {b / a:>14.2f}", flush=True)
    ratios = [b / a for a, b in zip(sps["plain"], sps[ours])]
    print(f"{'median':>5} {statistics.median(sps['plain']):>10.1f} {statistics.median(sps[ours]):>12.1f} "
          f"{statistics.median(ratios):>14.2f}   (target >= 1)", flush=True)
