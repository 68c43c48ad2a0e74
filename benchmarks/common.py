"""What the throughput benchmarks share: a script's own steps per second, read from the run it writes, and the
line that says on which machine and day a table was measured."""
import csv
import datetime
import os
import platform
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
