"""Size of rde_sac.py's checkpoint and the time to write it, for a DMC run with a full buffer.

Builds the paper's RDE+SAC (Table 4: N=2, 2x1024 hidden units, buffer 1e6) for a task's observation
and action sizes, fills the buffer with 1e6 transitions, takes one gradient step so that every
optimizer holds its state, and writes the checkpoint as a run does (temporary file, fsync, rename).

    python benchmarks/checkpoint_size.py                     # humanoid-run sizes (obs 67, action 21)
    python benchmarks/checkpoint_size.py --env cheetah-run   # obs 17, action 6
"""
import argparse
import os
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import rde_sac as R  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="humanoid-run")
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--num-members", type=int, default=2)
    p.add_argument("--hidden-size", type=int, default=1024)
    p.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    args = p.parse_args(argv)
    env = R.make_env(R.resolve_env_id(args.env, p.error))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    ens = R.Ensemble(args.num_members, obs_dim, act_dim, args.hidden_size, env.action_space.low,
                     env.action_space.high, 1.0)
    optimizers = R.make_optimizers(ens, 3e-4)
    rb = R.ReplayBuffer(args.buffer_size, obs_dim, act_dim, "cpu")
    rb.data.normal_()
    rb.size, rb.pos = args.buffer_size, 0
    R.sac_update(ens, optimizers, rb.sample(256), 0.99, 0.005, -float(act_dim))
    loop = {"global_step": args.buffer_size, "grad_step": args.buffer_size, "num_resets": 0, "episode": 0,
            "stats_sum": torch.zeros(4, args.num_members), "stats_count": 0,
            "chosen_counts": torch.zeros(args.num_members, dtype=torch.long), "checkpointed_at": 0, "rows": {}}
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        for with_buffer in (True, False):
            path = os.path.join(folder, "checkpoint.pt")
            start = time.perf_counter()
            R.save_checkpoint(path, ens, optimizers, rb, loop, with_buffer)
            seconds = time.perf_counter() - start
            print(f"{args.env} (obs {obs_dim}, action {act_dim}), N={args.num_members}, hidden {args.hidden_size}, "
                  f"buffer {args.buffer_size if with_buffer else 'left out'}: "
                  f"{os.path.getsize(path) / 2**20:.0f} MiB written in {seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main()
