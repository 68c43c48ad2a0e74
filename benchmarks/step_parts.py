"""Where an env step of a whole run goes: milliseconds per call inside the update, the composite action and the
replay buffer's sample and add, in rde_sac.py's and rde_wcsac.py's own loop (throughput.py's N = 2 against N = 1
settings, 1000 learning steps), with the run's steps per second beside them. Each run is a fresh process, its
script's functions wrapped in timers by this benchmark; this checkout against --before's, in alternating rounds.
A whole run's rate swings with the host; the update's time is what the members cost inside the loop (where the
environment has run in between), beside ab_update.py's update alone.

    python benchmarks/step_parts.py --before /tmp/before_wt --rounds 3     # about 5 minutes per script
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TASKS = {"rde_sac": ("sac_update", ["--env", "cheetah-run", "--hidden-size", "256", "--batch-size", "256"]),
         "rde_wcsac": ("wcsac_update", ["--env", "HalfCheetahSpeedLimit"])}
PARTS = ["update", "act", "sample", "add"]


def child(folder, script, members):
    """In this (fresh) process: one run of `folder`'s `script` with its parts timed; prints them as JSON."""
    sys.path[:0] = [HERE]
    from common import progress_sps, script_from
    module, (update, flags) = script_from(folder, script), TASKS[script]
    seconds, calls = dict.fromkeys(PARTS, 0.0), dict.fromkeys(PARTS, 0)

    def timed(owner, name, part):
        function = getattr(owner, name)

        def call(*args, **kwargs):
            start = time.perf_counter()
            out = function(*args, **kwargs)
            seconds[part], calls[part] = seconds[part] + time.perf_counter() - start, calls[part] + 1
            return out
        setattr(owner, name, call)
    for owner, name, part in [(module, update, "update"), (module, "composite_action", "act"),
                              (module.ReplayBuffer, "sample", "sample"), (module.ReplayBuffer, "add", "add")]:
        timed(owner, name, part)
    run_dir = os.path.join(tempfile.mkdtemp(prefix="step_parts_"), "run")
    module.main([*flags, "--num-members", str(members), "--reset-interval", "0", "--learning-starts", "1000",
                 "--total-timesteps", "2000", "--eval-interval", "10000000", "--eval-episodes", "1",
                 "--no-progress-bar", "--log-dir", run_dir])
    print(json.dumps({"sps": progress_sps(run_dir, 1000),
                      **{part: 1000 * seconds[part] / max(calls[part], 1) for part in PARTS}}))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", metavar="DIR", help="a checkout of an earlier commit: its scripts run beside")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--scripts", nargs="+", choices=list(TASKS), default=list(TASKS))
    p.add_argument("--child", nargs=3, metavar=("DIR", "SCRIPT", "N"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args.child[0], args.child[1], int(args.child[2]))
    sys.path[:0] = [HERE]
    import torch
    from common import machine_line, rounds_table, run_python
    folders = {"this": ROOT, **({args.before: args.before} if args.before else {})}
    print(f"# the parts of a whole run's step, ms per call (medians over rounds): {machine_line(torch.device('cpu'))}")
    print(f"{'script':<10} {'checkout':<22} {'N':>2} {'SPS':>6} " + " ".join(f"{part:>7}" for part in PARTS)
          + f" {'update by round':>18}")
    for script in args.scripts:
        def run(key, script=script):
            folder, members = key
            return json.loads(run_python(__file__, "--child", folders[folder], script, str(members)).splitlines()[-1])
        out = rounds_table(run, [(folder, n) for folder in folders for n in (1, 2)], args.rounds)
        for (folder, n), rows in out.items():
            medians = {key: statistics.median(row[key] for row in rows) for key in ["sps", *PARTS]}
            print(f"{script:<10} {folder:<22} {n:>2} {medians['sps']:>6.1f} "
                  + " ".join(f"{medians[part]:>7.2f}" for part in PARTS) + "   "
                  + " ".join(f"{row['update']:.2f}" for row in rows), flush=True)
        for folder in folders:
            member = [b["update"] - a["update"] for a, b in zip(out[folder, 1], out[folder, 2])]
            print(f"# {script} {folder}: the update's member ms (N = 2 less N = 1) by round "
                  + " ".join(f"{m:.2f}" for m in member) + f", median {statistics.median(member):.2f}", flush=True)


if __name__ == "__main__":
    main()
