"""The Lagrange multiplier after a long stretch under budget: WCSAC's code (lambda = softplus(raw), Adam on
raw; rde_wcsac.py's default) against rde_wcsac.py's --multiplier projected (Adam on lambda, projected onto
lambda >= 0), both on WCSAC's loss lambda * (d - CVaR), at --lr (WCSAC's command line runs the multiplier at
50 x Table 9's 1e-3: --lr 5e-2). The CVaR is held at 0 (under the budget d = 2.5) for
--under steps, then at d + --excess: the table gives lambda (and raw) at the switch and the number of steps
over budget until lambda reaches 0.1 and 1.

    python benchmarks/multiplier.py                  # about a minute
"""
import argparse
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import rde_wcsac as R  # noqa: E402


def softplus_multiplier(under, excess, budget, lr, cap):
    """WCSAC's parameterisation: raw from softplus^-1(ln 2) = 0, loss softplus(raw) * (d - CVaR) on raw."""
    raw = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam([raw], lr=lr)
    for cvar in [0.0] * under:
        opt.zero_grad()
        (F.softplus(raw) * (budget - cvar)).sum().backward()
        opt.step()
    rested, rested_raw, reached = F.softplus(raw).item(), raw.item(), {}
    for t in range(1, cap + 1):
        opt.zero_grad()
        (F.softplus(raw) * (budget - (budget + excess))).sum().backward()
        opt.step()
        for level in (0.1, 1.0):
            if level not in reached and F.softplus(raw).item() >= level:
                reached[level] = t
        if 1.0 in reached:
            break
    return rested, rested_raw, reached


def projected_multiplier(under, excess, budget, lr, cap):
    """rde_wcsac.py's multiplier_step on a one-member ensemble, lambda from ln 2."""
    ens = R.Ensemble(1, 2, 1, 4, np.array([-1.0]), np.array([1.0]), 1.0, math.log(2), 0.5, softplus=False)
    opt = R.make_optimizers(ens, lr, lr)["lambda"]
    for _ in range(under):
        R.multiplier_step(ens, opt, torch.zeros(1, 1), budget)
    rested, reached = ens.lagrange.item(), {}
    for t in range(1, cap + 1):
        R.multiplier_step(ens, opt, torch.full((1, 1), budget + excess), budget)
        for level in (0.1, 1.0):
            if level not in reached and ens.lagrange.item() >= level:
                reached[level] = t
        if 1.0 in reached:
            break
    return rested, None, reached


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--under", type=int, default=200_000, help="steps with the CVaR under the budget")
    p.add_argument("--excess", type=float, default=1.0, help="CVaR - d once over budget")
    p.add_argument("--budget", type=float, default=2.5, help="d (Table 9's 25 per 1000-step episode: 2.4999)")
    p.add_argument("--lr", type=float, default=1e-3, help="the multiplier's learning rate (Table 9's 1e-3; WCSAC's "
                   "command line: 5e-2)")
    p.add_argument("--cap", type=int, default=500_000, help="give up after this many steps over budget")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"# {args.under} steps with CVaR 0 under d = {args.budget}, then CVaR = d + {args.excess}; "
          f"Adam, lr {args.lr}")
    print(f"{'multiplier':<34} {'lambda at switch':>16} {'raw':>9} {'steps to 0.1':>13} {'steps to 1':>11}")
    for name, run in [("softplus(raw), Adam on raw (WCSAC)", softplus_multiplier),
                      ("projected, Adam on lambda (option)", projected_multiplier)]:
        rested, raw, reached = run(args.under, args.excess, args.budget, args.lr, args.cap)
        fmt = lambda level: str(reached[level]) if level in reached else f"> {args.cap}"  # noqa: E731
        print(f"{name:<34} {rested:>16.3g} {'' if raw is None else f'{raw:.1f}':>9} {fmt(0.1):>13} {fmt(1.0):>11}",
              flush=True)


if __name__ == "__main__":
    main()
