"""docs/porting.md runs as written: its code blocks, with the RDE section of each script pasted in unchanged, are a
per-member RDE+SAC in the CleanRL manner; on Pendulum-v1 its resets fall where num_resets_due says and a member
just reset is chosen less often than the member that judges it. The section also lifts out alone: executed with
only torch, math and numpy, its functions give the paper's numbers."""
import copy
import math
import os
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim

from conftest import ROOT

SCRIPTS = ["rde_sac", "rde_dqn", "rde_wcsac"]


def rde_section(script):
    """The text of a script's RDE section: from its banner to the next banner."""
    text = open(os.path.join(ROOT, f"{script}.py")).read()
    start = text.rindex("# ---", 0, text.index("\n# RDE:"))
    return text[start:text.index("\n# ---", text.index("\n# RDE:") + 1)]


def lifted(script):
    namespace = {"torch": torch, "math": math, "np": np}
    exec(compile(rde_section(script), f"{script}.py's RDE section", "exec"), namespace)
    return SimpleNamespace(**namespace)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_rde_section_lifts_out_whole_and_gives_the_papers_numbers(script):
    S = lifted(script)
    q = torch.tensor([1.0, 2.0, -4.0])  # Eq. 2, scale-free: softmax(beta * Q / max|Q|)
    assert torch.allclose(S.selection_probs(q, 2.0), torch.softmax(torch.tensor([0.5, 1.0, -2.0]), dim=0))
    p, chosen = S.draw_member(torch.tensor([0.0, 1.0]), 0)  # before the first reset: uniform
    assert torch.equal(p, torch.tensor([0.5, 0.5])) and chosen.shape == (1,)
    assert all(int(S.draw_member(torch.tensor([0.0, 1.0]), 1)[1]) == 1 for _ in range(20))
    assert torch.equal(S.draw_member(torch.tensor([float("nan"), 1.0]), 3)[0], torch.tensor([0.5, 0.5]))
    # T_reset 400 gradient steps, N = 2, RR 1: a reset every 200 env steps from step 0, members 0, 1, 0, ...
    assert S.members_due(199, 0, 400, 2, 1.0) == [] and S.members_due(200, 0, 400, 2, 1.0) == [0]
    assert S.members_due(600, 1, 400, 2, 1.0) == [1, 0] and S.members_due(600, 3, 400, 2, 1.0) == []
    assert S.members_due(10**6, 0, 0, 2, 1.0) == [] and S.num_resets_due(600, 400, 2, 1.0) == 3
    assert S.num_updates_due(300_000, 0, 1 / 3) == 100_000 and S.num_updates_due(99, 100, 4.0) == 0
    assert S.num_resets_due(600_000, 200_000, 1, 1 / 3) == 1 and S.num_resets_due(599_999, 200_000, 1, 1 / 3) == 0
    assert S.oldest_member(0, 3) == 0 and S.oldest_member(4, 3) == 1


# ----------------------------------------------------------------------------- a user's single-agent SAC, ported
class Actor(nn.Module):  # CleanRL's shape: get_action -> (action in the bounds, log-prob [B, 1], mean action)
    def __init__(self, obs_dim, act_dim, hidden=32, high=2.0):
        super().__init__()
        self.net, self.high = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2 * act_dim)), high

    def get_action(self, obs):
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        normal = torch.distributions.Normal(mean, log_std.clamp(-5, 2).exp())
        x = normal.rsample()
        y = torch.tanh(x)
        log_prob = (normal.log_prob(x) - torch.log(self.high * (1 - y.pow(2)) + 1e-6)).sum(-1, keepdim=True)
        return y * self.high, log_prob, torch.tanh(mean) * self.high


class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden=32):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, obs, action):
        return self.net(torch.cat([obs, action], dim=-1))


class ReplayBuffer:
    def __init__(self):
        self.rows = []

    def add(self, obs, action, reward, next_obs, terminated):
        self.rows.append(np.concatenate([obs, action, [reward], next_obs, [float(terminated)]]).astype(np.float32))

    def sample(self, batch_size):
        data = torch.as_tensor(np.stack([self.rows[i] for i in np.random.randint(len(self.rows), size=batch_size)]))
        obs, action, reward, next_obs, terminated = data.split([3, 1, 1, 3, 1], dim=-1)
        return obs, action, reward.flatten(), next_obs, terminated.flatten()  # [B]: never a [B, B] target


def ported(script):
    """docs/porting.md's code blocks, run in one namespace with `script`'s RDE section pasted in."""
    guide = open(os.path.join(ROOT, "docs", "porting.md")).read()
    namespace = {"torch": torch, "math": math, "np": np, "copy": copy, "optim": optim, "F": F,
                 "SimpleNamespace": SimpleNamespace, "Actor": Actor, "SoftQNetwork": SoftQNetwork}
    exec(compile(rde_section(script), f"{script}.py's RDE section", "exec"), namespace)
    for block in re.findall(r"```python\n(.*?)```", guide, flags=re.S):
        exec(compile(block, "docs/porting.md", "exec"), namespace)
    return SimpleNamespace(**namespace)


def test_the_guides_port_resets_on_schedule_and_chooses_a_fresh_member_less():
    import gymnasium as gym
    P = ported("rde_sac")
    np.random.seed(0)
    torch.manual_seed(0)
    env = gym.make("Pendulum-v1")
    env.action_space.seed(0)
    args = SimpleNamespace(num_members=2, total_timesteps=1200, learning_starts=100, batch_size=32, lr=3e-3,
                           gamma=0.99, tau=0.005, beta=50.0, replay_ratio=1.0, reset_interval=800, seed=0)
    members, chosen_log, resets_log = P.train(env, ReplayBuffer(), args)
    # One reset every T_reset / N = 400 env steps from step 0, members 0, 1, 0; each with the updates owed by then.
    due = [s for s in range(1, 1201) if P.num_resets_due(s, 800, 2, 1.0) > P.num_resets_due(s - 1, 800, 2, 1.0)]
    assert [s for s, _, _ in resets_log] == due == [400, 800, 1200]
    assert [k for _, _, k in resets_log] == [0, 1, 0]
    assert [u for _, u, _ in resets_log] == [P.num_updates_due(s, 100, 1.0) for s in due] == [300, 700, 1100]
    shares = []  # the fresh member's share of the actions in the 100 steps after each reset (its partner: the rest)
    for step, _, k in resets_log[:2]:
        after = [c for s, c, _ in chosen_log if step < s <= step + 100]
        shares.append(sum(c == k for c in after) / len(after))
    before = [c for s, c, _ in chosen_log if 100 < s <= 400]
    assert abs(sum(c == 0 for c in before) / len(before) - 0.5) < 0.1  # uniform before the first reset
    assert max(shares) < 0.5 and sum(shares) / len(shares) < 0.45, shares
