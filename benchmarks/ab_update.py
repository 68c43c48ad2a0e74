"""One gradient step alone, rde_sac.py's and rde_wcsac.py's, at N = 1 and 2 (256 units, batch 256, cheetah's
sizes: obs 17, action 6), this checkout's against earlier ones', interleaved and in reverse order every other
round (benchmarks/common.py rounds_table); each measurement the median of 5 steps. Without the environment, the
buffer's adds and the logging of a whole run, what a member adds to a step reads off more steadily than from
throughput.py's runs: N2/N1 and "member ms" (an N = 2 step's time less an N = 1 step's).

    git worktree add /tmp/before_wt COMMIT && python benchmarks/ab_update.py --before /tmp/before_wt
"""
import argparse
import inspect
import os
import statistics
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import rde_sac  # noqa: E402
import rde_wcsac  # noqa: E402
from common import machine_line, rounds_table, script_from, step_timer  # noqa: E402


def stepper(script, N):
    """A function timing one update of `script` (rde_sac or rde_wcsac module) at N members: the median of 5."""
    torch.manual_seed(0)
    rng, low, high = np.random.default_rng(0), -np.ones(6, np.float32), np.ones(6, np.float32)
    rb = script.ReplayBuffer(3000, 17, 6, "cpu")
    if hasattr(script, "wcsac_update"):
        ens = script.Ensemble(N, 17, 6, 256, low, high, 0.1, 1.0, 0.5)
        optimizers = script.make_optimizers(ens, 3e-4, 1.5e-2)
        damping = (10.0,) if "damping" in inspect.signature(script.wcsac_update).parameters else ()
        for _ in range(3000):
            rb.add(rng.standard_normal(17), rng.uniform(-1, 1, 6), 0.0, 0.0, rng.standard_normal(17), False)
        return step_timer(lambda: script.wcsac_update(ens, optimizers, rb.sample(256), 0.99, 0.005, -6.0, 10.0,
                                                      *damping), 5)
    ens = script.Ensemble(N, 17, 6, 256, low, high, 0.1)
    optimizers = script.make_optimizers(ens, 3e-4)
    for _ in range(3000):
        rb.add(rng.standard_normal(17), rng.uniform(-1, 1, 6), 0.0, rng.standard_normal(17), False)
    return step_timer(lambda: script.sac_update(ens, optimizers, rb.sample(256), 0.99, 0.005, -6.0), 5)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", metavar="DIR", nargs="+", default=[], help="checkouts of earlier commits")
    p.add_argument("--rounds", type=int, default=10)
    args = p.parse_args(argv)
    versions = {"this": (rde_sac, rde_wcsac)}
    versions.update({d: (script_from(d, "rde_sac"), script_from(d, "rde_wcsac")) for d in args.before})
    steppers = {(i, v, N): stepper(m, N) for v, ms in versions.items() for i, m in enumerate(ms) for N in (1, 2)}
    print(f"# one update alone: {machine_line(torch.device('cpu'))}")
    times = rounds_table(lambda key: steppers[key](), list(steppers), args.rounds)
    print(f"{'script':<10} {'checkout':<24} {'N=1 ms':>8} {'N=2 ms':>8} {'N2/N1':>6} {'member ms':>9}")
    for i, script in enumerate(["rde_sac", "rde_wcsac"]):
        for v in versions:
            a, b = times[(i, v, 1)], times[(i, v, 2)]
            print(f"{script:<10} {v:<24} {1e3 * statistics.median(a):>8.2f} {1e3 * statistics.median(b):>8.2f} "
                  f"{statistics.median([y / x for x, y in zip(a, b)]):>6.2f} "
                  f"{1e3 * statistics.median([y - x for x, y in zip(a, b)]):>9.2f}")
    print("# medians over rounds of each time, of N2/N1 and of member ms (an N = 2 step's time less an N = 1 step's)")


if __name__ == "__main__":
    main()
