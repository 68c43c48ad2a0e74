"""RDE+DQN: Reset with Deep Ensemble agents on top of DQN, for MiniGrid and Atari-100k.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep
Ensemble Agents", NeurIPS 2023. N DQN agents share one replay buffer, are reset one at a time
(Sec. 3.1) and are composed into the single agent that acts: with probability epsilon a random
action, otherwise each member's greedy action is scored by the Q-network of the member reset
longest ago and one is sampled by Eq. 2 (Sec. 3.2). Algorithm 1 is the training loop in `main`.

    python rde_dqn.py --env MiniGrid-FourRooms-v0 --replay-ratio 0.5          # RDE+DQN (N=2)
    python rde_dqn.py --env Pong --replay-ratio 4 --num-members 1            # SR+DQN
    python rde_dqn.py --env Pong --num-members 1 --reset-interval 0          # DQN
"""
import argparse
import csv
import ctypes
import difflib
import fcntl
import importlib
import json
import math
import os
import random
import sys
import time
from fractions import Fraction
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# The defaults that differ by task family: (Atari-100k: Table 7, MiniGrid: Table 8, classic control: ours, for quick
# runs). A flag left unset (None) takes its family's; * marks what the paper does not give (docs/rde_dqn.md).
FAMILIES = ("atari", "minigrid", "classic")
PER_TASK = {
    "total_timesteps": (100_000, 1_000_000, 50_000),
    "learning_starts": (10_000, 10_000, 1000),  # MiniGrid*: Atari's
    "batch_size": (32, 256, 128),
    "buffer_size": (100_000, 500_000, 50_000),
    "lr": (1e-4, 1e-4, 2.5e-4),
    "optimizer": ("adam", "rmsprop", "adam"),
    "hidden_size": (512, 256, 64),  # MiniGrid*: Sec. 4.1 says "5 layers MLPs" only
    "tau": (0.005, 1.0, 1.0),
    "target_update_interval": (1, 1000, 500),
    "start_e": (1.0, 0.9, 1.0),
    "end_e": (0.01, 0.05, 0.05),  # Atari*: DrQ(epsilon)'s
    "exploration_steps": (10_000, 100_000, 10_000),
    "reward_scale": (1.0, 10.0, 1.0),  # App. B.3: MiniGrid's R_1 = 10
    "reset_interval": (80_000, 200_000, 20_000),  # Atari: Table 6 by game, below; MiniGrid: Table 8 by task
    "reset_depth": (1, "all", "all"),  # Atari: Table 7 by game, below; MiniGrid*: Sec. 4.3's reset-all
    "eval_interval": (25_000, 10_000, 5000),  # *
    "checkpoint_interval": (25_000, 100_000, 100_000),  # *: a quarter of Atari's 100k-step run
}
# Per game: Table 6's reset interval 4e4 (the other games 8e4) and Table 7's reset depth 2 (the other games 1).
RESET_INTERVAL_40K = {"Assault", "Asterix", "BattleZone", "Boxing", "CrazyClimber", "Freeway", "Frostbite", "Krull",
                      "MsPacman", "Qbert", "Seaquest", "UpNDown"}
RESET_LAST_2 = {"Amidar", "Asterix", "BankHeist", "Freeway", "Frostbite", "Gopher", "Hero", "Kangaroo", "Pong"}


def per_task(name):
    return "; None: " + ", ".join(f"{family} {value}" for family, value in zip(FAMILIES, PER_TASK[name]))


def arguments():
    """Every flag with its default, a None one its task family's (PER_TASK); parse_args fills and checks them."""
    p = Parser(prog="rde_dqn.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    on_off = argparse.BooleanOptionalAction
    g = p.add_argument_group("experiment").add_argument
    g("--env", "--env-id", dest="env", default="MiniGrid-FourRooms-v0", help="Atari-100k game (Pong, MsPacman, ...) "
      "or ALE id; MiniGrid task (Table 8) or id; or a gymnasium id with discrete actions (CartPole-v1)")
    g("--exp-name", default="rde_dqn", help="name used in the default run folder")
    g("--seed", type=integer, default=1, help="seed of python, numpy, torch and the environment")
    g("--cuda", action=on_off, default=True, help="use CUDA if available")
    g("--torch-deterministic", action=on_off, default=True, help="set torch.backends.cudnn.deterministic")
    g("--total-timesteps", type=integer, default=None, help="environment steps" + per_task("total_timesteps"))
    g = p.add_argument_group("DQN (defaults: Table 7 for Atari-100k, Table 8 for MiniGrid)").add_argument
    g("--learning-starts", type=integer, default=None, help="initial random steps" + per_task("learning_starts"))
    g("--batch-size", type=integer, default=None, help="minibatch size" + per_task("batch_size"))
    g("--buffer-size", type=integer, default=None, help="replay buffer capacity" + per_task("buffer_size"))
    g("--gamma", type=float, default=0.99, help="discount factor")
    g("--tau", type=float, default=None, help="target update weight, 1 = hard copy" + per_task("tau"))
    g("--target-update-interval", type=integer, default=None,
      help="env steps between target updates" + per_task("target_update_interval"))
    g("--lr", type=float, default=None, help="learning rate" + per_task("lr"))
    g("--optimizer", choices=["adam", "rmsprop"], default=None, help="optimizer" + per_task("optimizer"))
    g("--max-grad-norm", type=float, default=10.0, help="clip each member's gradient norm (Table 7)")
    g("--reward-scale", type=float, default=None,
      help="factor on the reward the learner sees (returns are logged unscaled)" + per_task("reward_scale"))
    g("--hidden-size", type=integer, default=None, help="hidden units (CNN: 1 layer, MLP: 4)" + per_task("hidden_size"))
    g("--start-e", type=float, default=None, help="initial epsilon" + per_task("start_e"))
    g("--end-e", type=float, default=None, help="final epsilon" + per_task("end_e"))
    g("--exploration-steps", type=integer, default=None,
      help="env steps of linear epsilon decay, from step 0" + per_task("exploration_steps"))
    g = p.add_argument_group("RDE (defaults: Tables 6-8)").add_argument
    g("--num-members", type=integer, default=2, help="ensemble size N (1 = DQN or SR+DQN)")
    g("--replay-ratio", type=ratio, default=1.0, help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g("--reset-interval", type=integer, default=None, help="T_reset in gradient steps of one member; resets are "
      "T_reset/(N*RR) env steps apart; 0 = never" + per_task("reset_interval") + "; 4e4 for the 12 games of Table 6's "
      "first row (MsPacman, ...), 1e5 for FourRooms and SimpleCrossing (Table 8)")
    g("--reset-depth", default=None, help="final layers to re-draw (1-5), or 'all'" + per_task("reset_depth")
      + "; 2 for the 9 games of Table 7 (Pong, ...)")
    g("--beta", type=float, default=50.0, help="action-select coefficient of Eq. 2")
    g = p.add_argument_group("evaluation, logging and checkpoints (ours: the paper does not give them)").add_argument
    g("--eval-interval", type=integer, default=None, help="env steps between evaluations" + per_task("eval_interval"))
    g("--eval-episodes", type=integer, default=10, help="episodes (whole games on Atari) per evaluation")
    g("--eval-epsilon", type=float, default=0.001, help="epsilon of the evaluated composite agent")
    g("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g("--overwrite", action="store_true", help="replace the logs of another run in --log-dir (else refused)")
    g("--tensorboard", action=on_off, default=False, help="also write TensorBoard scalars (pip install tensorboard)")
    g("--progress-bar", action=on_off, default=True, help="show a progress bar")
    g("--threads", type=integer, default=0, help="torch's CPU threads; 0: as many as the cores other processes "
      "leave free, checked at every progress row (OMP_NUM_THREADS, where set, fixes the count)")
    g("--save-model", action=on_off, default=False, help="write the final weights to <log-dir>/model.pt")
    g("--checkpoint-interval", type=integer, default=None, help="env steps between checkpoints, each written at the "
      "next episode end (a whole game on Atari); 0 = none" + per_task("checkpoint_interval"))
    g("--checkpoint-buffer", choices=["yes", "no"], default="yes", help="keep the replay buffer in checkpoints "
      "('no': a resumed run refills an empty buffer, which changes the algorithm)")
    g("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR from its checkpoint with its "
      "config.json (only --cuda and --progress-bar may differ)")
    return p


# ---------------------------------------------------------------------------------------------
# Networks, batched over the ensemble: every parameter has the member as dim 0, one kernel per layer for all
# members. Layers are drawn from the output backwards by `init_member`, so that re-drawing the last d layers of
# member k draws what a fresh build draws first.
class EnsembleLinear(nn.Module):
    """A linear layer per member: y[k] = x[k] @ W[k] + b[k]; x may omit the member dim."""

    def __init__(self, ens_shape, in_features, out_features):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(*ens_shape, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(*ens_shape, 1, out_features))

    def init_member(self, k):
        bound = 1 / math.sqrt(self.weight.shape[-2])  # nn.Linear's default initialisation
        self.weight[k].uniform_(-bound, bound)  # in place: the optimizer keeps holding this tensor
        self.bias[k].uniform_(-bound, bound)

    def forward(self, x):
        if x.dim() == 2:  # an input shared by all members: [B, in] seen as [N, B, in], without a copy
            x = x.expand(self.weight.shape[0], *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)  # one fused batched matmul for all members


class EnsembleConv2d(nn.Module):
    """A conv layer per member as one grouped convolution. Weight [N, out, in, k, k]; input [B, N*in, H, W]
    (member-major channels) or [B, in, H, W] shared by all members; output [B, N*out, H', W']."""

    def __init__(self, num_members, in_channels, out_channels, kernel_size, stride):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(num_members, out_channels))
        self.stride = stride

    def init_member(self, k):
        bound = 1 / math.sqrt(self.weight[0, 0].numel())  # nn.Conv2d's default initialisation (fan-in)
        self.weight[k].uniform_(-bound, bound)
        self.bias[k].uniform_(-bound, bound)

    def forward(self, x):
        N, _, in_channels = self.weight.shape[:3]
        groups = N if x.shape[1] == N * in_channels else 1  # a shared input feeds all N filter banks at once
        return F.conv2d(x, self.weight.flatten(0, 1), self.bias.flatten(), self.stride, groups=groups)


NUM_LAYERS = 5  # both Q-networks: Nature CNN (3 conv + 2 linear) for Atari, 5-layer MLP otherwise (Sec. 4.1)


class QNetwork(nn.Module):
    """N Q-networks: obs [B, ...] -> Q [N, B, A]. Nature CNN for Atari (Table 7: 32, 64, 64 channels, 8/4/3
    filters, strides 4/2/1, 512 hidden), else a 5-layer MLP (Sec. 4.1)."""

    def __init__(self, N, obs_shape, num_actions, hidden, cnn):
        super().__init__()
        self.cnn = cnn
        convs = [EnsembleConv2d(N, i, o, k, s) for i, o, k, s in [(obs_shape[0], 32, 8, 4), (32, 64, 4, 2),
                                                                  (64, 64, 3, 1)]] if cnn else []
        sizes = [64 * 7 * 7, hidden, num_actions] if cnn else [obs_shape[0], *[hidden] * 4, num_actions]
        self.layers = nn.ModuleList(convs + [EnsembleLinear((N,), i, o) for i, o in zip(sizes[:-1], sizes[1:])])

    def forward(self, obs):
        *hidden, output = self.layers  # a list (slicing a ModuleList builds a new one, each call)
        x = obs
        if self.cnn:
            x = obs.float() / 255.0
            for conv in hidden[:3]:
                x = conv(x).relu_()  # [B, N * channels, H, W]; in place: conv keeps its input only
            x, hidden = x.view(x.shape[0], hidden[0].weight.shape[0], -1).transpose(0, 1), hidden[3:]  # [N, B, 3136]
        for layer in hidden:
            x = layer(x).relu_()
        return output(x)


class Ensemble(nn.Module):
    """N DQN agents: online Q-networks and their targets."""

    def __init__(self, num_members, obs_shape, num_actions, hidden, cnn):
        super().__init__()
        self.num_members = num_members
        self.q = QNetwork(num_members, obs_shape, num_actions, hidden, cnn)
        self.q_target = QNetwork(num_members, obs_shape, num_actions, hidden, cnn)
        self.q_target.requires_grad_(False)
        for k in range(num_members):
            self.init_member(k, NUM_LAYERS)

    @torch.no_grad()
    def init_member(self, k, depth):
        """Draw the last `depth` layers of member k afresh (output layer first) and copy them to its target."""
        for layer, target in zip(self.q.layers[::-1][:depth], self.q_target.layers[::-1][:depth]):
            layer.init_member(k)
            for t, s in zip(target.parameters(), layer.parameters()):
                t[k] = s[k]

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in zip(self.q_target.parameters(), self.q.parameters()):
            target.lerp_(source, tau)  # tau = 1: lerp_ returns `source` exactly (a hard copy)


class EnsembleAdam(torch.optim.Optimizer):
    """torch.optim.Adam over parameters whose dim 0 is the member, with a step count per member of every parameter,
    so that `reset_member` can make one member's state (in all or some parameters) a fresh Adam's. The parameters,
    their gradients and the state live in flat tensors, each parameter's a view of them; a step is one call of
    torch's fused Adam kernel (torch.optim.Adam(fused=True)'s) over a block per (parameter, member), each block
    with its own step count. Build it once the parameters are on their device; its zero_grad zeroes the gradients
    in place (they stay views)."""
    STATE = ["exp_avg", "exp_avg_sq"]

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-8):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps))
        self.flatten()

    @torch.no_grad()
    def flatten(self):
        (group,) = self.param_groups
        params, N = group["params"], group["params"][0].shape[0]
        self.flat = {"param": torch.cat([p.flatten() for p in params])}
        self.flat.update({key: torch.zeros_like(self.flat["param"]) for key in ["grad", *self.STATE]})
        self.flat["step"] = torch.zeros(len(params), N, device=params[0].device)  # float32, as torch's Adam counts
        views = {key: [v.view_as(p) for v, p in zip(value.split([p.numel() for p in params]), params)]
                 for key, value in self.flat.items() if key != "step"}
        views["step"] = list(self.flat["step"])
        self.grads, self.views = views["grad"], []  # self.views: each parameter's state, load_state_dict's target
        for j, p in enumerate(params):
            p.data, p.grad = views["param"][j], views["grad"][j]
            self.views.append({key: views[key][j] for key in ["step", *self.STATE]})
            self.state[p] = dict(self.views[j])
        # Block j * N + k: member k of parameter j, a view of the flat tensors (the fused kernel takes tensor lists).
        self.blocks = {key: [b for v in value for b in v.unbind(0)] for key, value in views.items()}

    def zero_grad(self, set_to_none=True):
        """All gradients to 0 in one op; they stay attached, as views of the flat gradient, whatever set_to_none."""
        self.flat["grad"].zero_()
        for p, g in zip(self.param_groups[0]["params"], self.grads):
            p.grad = g

    @torch.no_grad()
    def step(self):
        (group,), b = self.param_groups, self.blocks
        (beta1, beta2), lr, eps = group["betas"], group["lr"], group["eps"]
        self.flat["step"] += 1
        torch._fused_adam_(b["param"], b["grad"], b["exp_avg"], b["exp_avg_sq"], [], b["step"], amsgrad=False,
                           lr=lr, beta1=beta1, beta2=beta2, weight_decay=0.0, eps=eps, maximize=False)

    step.hooked = True  # keeps torch from wrapping step() in profiler hooks: 0.1 ms a call on a CPU, unused here

    @torch.no_grad()
    def reset_member(self, k, params=None):
        """Member k's state in `params` (default: all) becomes a fresh Adam's: moments and step count 0."""
        for p in self.state if params is None else params:
            for value in self.state[p].values():
                value[k] = 0

    @torch.no_grad()
    def load_state_dict(self, state_dict):
        """torch's, then the loaded state copied into the flat tensors (torch's load makes new ones). The bias
        corrections that states saved on 2026-12-16 also hold are left out: the kernel takes them from the counts."""
        super().load_state_dict(state_dict)
        for p, views in zip(self.param_groups[0]["params"], self.views):
            loaded, self.state[p] = self.state[p], dict(views)
            for key, value in views.items():
                value.copy_(loaded[key])


# ---------------------------------------------------------------------------------------------
# Replay buffer: single frames stored once, on the training device. Slot i holds the newest frame of s_t with a_t,
# the clipped reward and the learning terminal; s_{t+1} is slot i + 1. An episode's last observation takes a slot
# of its own, which starts no transition. Stacks are rebuilt at sampling time, repeating an episode's first frame
# before its start (FrameStackObservation's padding). Vectors (stack 1), small beside a frame, keep s_{t+1} in
# slot i too (next_frames): every slot is then a transition, and a minibatch is a plain uniform draw.
class ReplayBuffer:
    TENSORS = ["frames", "next_frames", "action", "reward", "terminal", "first", "valid"]  # what a checkpoint keeps

    def __init__(self, capacity, frame_shape, dtype, stack, device):
        self.frames = torch.zeros(capacity, *frame_shape, dtype=dtype, device=device)
        self.next_frames = torch.zeros(capacity if stack == 1 else 0, *frame_shape, dtype=dtype, device=device)
        self.action = torch.zeros(capacity, dtype=torch.long, device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.terminal = torch.zeros(capacity, device=device)
        self.first = torch.zeros(capacity, dtype=torch.bool, device=device)  # slot starts an episode
        self.valid = torch.zeros(capacity, dtype=torch.bool, device=device)  # slot starts a stored transition
        self.capacity, self.stack, self.size, self.pos, self.new_episode, self.newest = capacity, stack, 0, 0, True, 0

    def _write_frame(self, obs, first):
        j = self.pos
        self.frames[j] = torch.as_tensor(obs[-1] if self.stack > 1 else obs)
        self.first[j] = first
        self.valid[j:j + self.stack] = False  # slot j and the slots whose stacks needed its old frame
        if j + self.stack > self.capacity:
            self.valid[:j + self.stack - self.capacity] = False  # (the same, past the end of the ring)
        self.pos, self.size = (j + 1) % self.capacity, min(self.size + 1, self.capacity)

    def add(self, obs, action, reward, terminal, next_obs, episode_end):
        if self.stack == 1:
            i, self.pos, self.size = self.pos, (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)
            self.frames[i], self.next_frames[i] = torch.as_tensor(obs), torch.as_tensor(next_obs)
            self.action[i], self.reward[i], self.terminal[i] = int(action), float(reward), float(terminal)
            return
        if self.new_episode:
            self._write_frame(obs, first=True)
        i = (self.pos - 1) % self.capacity  # the slot of obs
        self.action[i], self.reward[i], self.terminal[i] = int(action), float(reward), float(terminal)
        self._write_frame(next_obs, first=False)
        self.valid[i], self.newest, self.new_episode = True, i, episode_end

    def _stack(self, idx):
        """Frame indices [B, stack] (oldest first) of the observations at slots idx."""
        cols, same_episode = [idx], torch.ones_like(idx, dtype=torch.bool)
        for d in range(1, self.stack):
            same_episode = same_episode & ~self.first[(idx - d + 1) % self.capacity]
            cols.append(torch.where(same_episode, (idx - d) % self.capacity, cols[-1]))
        return torch.stack(cols[::-1], dim=1)

    def sample(self, batch_size, tries=16):
        if self.stack == 1:
            idx = torch.randint(0, self.size, (batch_size,), device=self.frames.device)
            return self.frames[idx], self.action[idx], self.reward[idx], self.next_frames[idx], self.terminal[idx]
        # Uniform over valid slots without a host sync: the first valid one of `tries` uniform draws. Few slots are
        # invalid (one per episode, and `stack` at the write position), so all `tries` miss with probability
        # (invalid fraction)^16; those fall back to the newest transition.
        cand = torch.randint(0, self.size, (tries, batch_size), device=self.frames.device)
        ok = self.valid[cand]
        idx = cand.gather(0, ok.byte().argmax(dim=0, keepdim=True)).squeeze(0)
        idx = torch.where(ok.any(dim=0), idx, self.newest)
        obs, next_obs = (self.frames[self._stack(i)] for i in (idx, (idx + 1) % self.capacity))
        return obs, self.action[idx], self.reward[idx], next_obs, self.terminal[idx]


# ---------------------------------------------------------------------------------------------
# RDE: the schedule of Alg. 1, the selection of Eq. 2 and the reset of one member (Sec. 3).
# Pure functions of their arguments; rde_sac.py and rde_wcsac.py carry the same copies.
def selection_probs(q_values, beta):
    """p_select of Eq. 2 over the last dim (the N proposals): softmax(beta * Q / max|Q|).

    Departs from the printed temperature alpha = beta / max Q, under which Q / alpha = Q * max Q / beta:
    that scales with Q (the opposite of its stated purpose), sharpens as beta shrinks, flips sign
    when max Q < 0 and divides by zero at beta = 0. Dividing by max|Q| (the absolute value is Eq. 3's)
    makes p_select invariant to the scale of Q, uniform at beta = 0, sharper as beta grows,
    order-preserving for any sign of Q, and finite for any finite Q (the logits lie in [-|beta|, |beta|]).
    """
    scale = q_values.abs().amax(dim=-1, keepdim=True).clamp_min(torch.finfo(q_values.dtype).tiny)
    return torch.softmax(beta * (q_values / scale), dim=-1)


def exact_ratio(replay_ratio):
    """The replay ratio as an exact fraction: 0.3333333333333333 (1/3) is 1/3, so that 3e5 env steps owe
    exactly 1e5 gradient steps and a reset due at 6e5 falls at 600000. A Fraction is returned as it is."""
    if isinstance(replay_ratio, Fraction):
        return replay_ratio
    return Fraction(replay_ratio).limit_denominator(10**6)


def num_updates_due(global_step, learning_starts, replay_ratio):
    """Gradient steps owed after `global_step` env steps: RR per step once learning starts (Alg. 1).
    In integers (floor division), which a loop asking at every step can afford; Fraction arithmetic it cannot."""
    rr = exact_ratio(replay_ratio)
    return max(0, (global_step - learning_starts) * rr.numerator // rr.denominator)


def num_resets_due(global_step, reset_interval, num_members, replay_ratio):
    """Resets owed after `global_step` env steps: one every T_reset / (N * RR) env steps from step 0
    (Sec. 4.1: T_reset counts gradient steps of one member). reset_interval 0 means never."""
    if reset_interval == 0:
        return 0
    rr = exact_ratio(replay_ratio)
    return global_step * num_members * rr.numerator // (rr.denominator * reset_interval)


def oldest_member(num_resets, num_members):
    """The member reset longest ago (Sec. 3.2): after the j-th reset (of member (j-1) % N) it is j % N.
    Before any reset every member is as old as the others; p_select is then uniform."""
    return num_resets % num_members


def reset_member(ens, optimizer, k, depth):
    """Alg. 1, 'Reset theta_k' with a reset depth (Sec. 4.1): the last `depth` layers of member k's Q-network are
    drawn afresh, copied into its target network, and their optimizer state becomes a fresh optimizer's. Earlier
    layers, other members and the replay buffer do not change."""
    ens.init_member(k, depth)
    optimizer.reset_member(k, [p for layer in ens.q.layers[::-1][:depth] for p in layer.parameters()])


@torch.no_grad()
def composite_action(ens, obs, beta, num_resets, generator=None):
    """Alg. 1 for DQN: every member proposes its greedy action a^i; the oldest member's Q scores each proposal;
    one is sampled with p_select (Eq. 2), uniform before the first reset. obs [1, ...]; returns the action [1]
    and the chosen member [1], both on the device."""
    q = ens.q(obs).squeeze(1)  # [N, A]: one batched forward gives every member's Q
    proposals = q.argmax(dim=-1)  # [N]
    if ens.num_members == 1:  # p_select = [1]: the one proposal is the action, nothing to draw
        return proposals, torch.zeros(1, dtype=torch.long, device=q.device)
    if num_resets == 0:
        p_select = torch.full((ens.num_members,), 1 / ens.num_members, device=q.device)
    else:
        p_select = selection_probs(q[oldest_member(num_resets, ens.num_members), proposals], beta)
        # A diverged Q's NaN must not reach multinomial (on CUDA: a device assert); RunLog.episode stops the run.
        p_select = torch.where(p_select.isfinite().all(), p_select, 1 / len(p_select))
    chosen = torch.multinomial(p_select, 1, generator=generator)
    return proposals[chosen], chosen


def select_action(ens, obs, epsilon, beta, num_resets, num_actions, device, rng=np.random, generator=None):
    """Epsilon-greedy around the composite agent: the coin is tossed first, and a random action involves no member.
    Draws from `rng` (np.random or a RandomState) and `generator` (torch's; None: the global one). Returns the
    action (a Python int) and the chosen member (a tensor [1] on the device, or None)."""
    if rng.random() < epsilon:
        return int(rng.randint(num_actions)), None
    action, chosen = composite_action(ens, torch.as_tensor(np.asarray(obs)[None], device=device), beta, num_resets,
                                      generator)
    return action.tolist()[0], chosen  # the action's copy to the host: the step's one sync


def linear_schedule(start_e, end_e, duration, t):
    """Epsilon after t env steps: linear from start_e to end_e over `duration` steps (Tables 7-8)."""
    frac = min(t / duration, 1.0)
    return (1 - frac) * start_e + frac * end_e  # exactly end_e from `duration` on


# ---------------------------------------------------------------------------------------------
# DQN's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N'): one optimizer
# (EnsembleAdam above, or Table 8's RMSprop), losses [N] (one per member), shapes [N, B] throughout.
class EnsembleRMSprop(EnsembleAdam):
    """torch.optim.RMSprop (alpha 0.99, eps 1e-8, no momentum, not centred; Table 8's MiniGrid optimizer) over
    parameters with the member as dim 0, on EnsembleAdam's flat tensors. Its one state, the running mean of g^2,
    is what EnsembleAdam's `reset_member` zeroes (with the step count): that member's next step is a fresh
    RMSprop's."""
    STATE = ["square_avg"]

    def __init__(self, params, lr, alpha=0.99, eps=1e-8):
        torch.optim.Optimizer.__init__(self, params, dict(lr=lr, alpha=alpha, eps=eps))
        self.flatten()

    @torch.no_grad()
    def step(self):
        (group,), f = self.param_groups, self.flat
        f["step"] += 1  # unused by the step, counted as torch's RMSprop counts it
        f["square_avg"].mul_(group["alpha"]).addcmul_(f["grad"], f["grad"], value=1 - group["alpha"])
        f["param"].addcdiv_(f["grad"], f["square_avg"].sqrt().add_(group["eps"]), value=-group["lr"])

    step.hooked = True  # bare, as EnsembleAdam's


def make_optimizer(ens, name, lr):
    """One optimizer over the whole Q-network, one fused call (Adam) or three ops (RMSprop) per step; its state is
    per parameter and member, so a reset of depth d clears exactly the last d layers' state of one member
    (reset_member)."""
    return {"adam": EnsembleAdam, "rmsprop": EnsembleRMSprop}[name](ens.q.parameters(), lr)


def dqn_loss(ens, batch, gamma):
    obs, action, reward, next_obs, terminal = batch
    with torch.no_grad():
        next_q = ens.q_target(next_obs).max(dim=-1).values  # [N, B]
        # Bootstrap through time-limit truncation: only a terminal (or, on Atari, a lost life) stops the return.
        target = reward + gamma * (1 - terminal) * next_q
    q_all = ens.q(obs)  # [N, B, A]
    q = q_all.gather(-1, action.view(1, -1, 1).expand(q_all.shape[0], -1, 1)).squeeze(-1)
    # Huber loss, as SB3's DQN (the paper's codebase); the paper does not name its loss.
    return F.smooth_l1_loss(q, target, reduction="none").mean(dim=-1), q.detach().mean(dim=-1)


@torch.no_grad()
def clip_grad_norm_per_member(optimizer, max_norm):
    """torch.nn.utils.clip_grad_norm_ applied to each member alone (members are separate agents), on the optimizer's
    gradient blocks: their norms in one call, then one norm and one scale per member."""
    grads, N = optimizer.grads, optimizer.grads[0].shape[0]
    norm = torch.stack(torch._foreach_norm(optimizer.blocks["grad"])).view(-1, N).norm(dim=0)  # [N]
    scale = (max_norm / (norm + 1e-6)).clamp_(max=1.0).view(N, 1)
    torch._foreach_mul_([g.view(N, -1) for g in grads], [scale] * len(grads))


STATS = ["q_loss", "q_value"]  # dqn_update's, per member, in progress.csv


def dqn_update(ens, optimizer, batch, gamma, max_grad_norm):
    """One gradient step of every member. Returns detached per-member STATS [2, N] (no host sync)."""
    loss, q = dqn_loss(ens, batch, gamma)
    optimizer.zero_grad()
    loss.sum().backward()
    clip_grad_norm_per_member(optimizer, max_grad_norm)
    optimizer.step()
    return torch.stack([loss.detach(), q])


@torch.no_grad()
def evaluate(ens, env, episodes, epsilon, beta, num_resets, device, seed, global_step):
    """The composite agent with a small epsilon, proposals sampled from p_select as in training; on Atari whole
    games, unclipped. Its random draws come from generators of its own, seeded by (seed, step), so that how often
    and how long one evaluates never changes the training run. Returns the evaluation row."""
    rng = np.random.RandomState(episode_seed(seed, 1, global_step))
    generator = torch.Generator(device).manual_seed(episode_seed(seed, 1, global_step))
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 1, global_step, i))
        done, ret = False, 0.0
        while not done:
            action, _ = select_action(ens, obs, epsilon, beta, num_resets, int(env.action_space.n), device, rng,
                                      generator)
            obs, reward, terminated, truncated, _ = env.step(action)
            ret, done = ret + float(reward), terminated or truncated
        returns.append(ret)
    return {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns))}


# ---------------------------------------------------------------------------------------------
# Algorithm 1. The edges it calls (arguments, environments, the run folder, logs, checkpoints) follow it.
def main(argv=None):
    args = parse_args(argv)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    atari = args.family == "atari"
    env, eval_env = make_env(args.env_id, args.family), make_env(args.env_id, args.family)
    obs_shape, num_actions, N = env.observation_space.shape, int(env.action_space.n), args.num_members
    depth, rr = NUM_LAYERS if args.reset_depth == "all" else args.reset_depth, exact_ratio(args.replay_ratio)
    # Alg. 1: initialise N agents (theta_1..theta_N) and the replay buffer D.
    ens = Ensemble(N, obs_shape, num_actions, args.hidden_size, cnn=atari).to(device)
    optimizer = make_optimizer(ens, args.optimizer, args.lr)
    # A run shorter than --buffer-size keeps every transition: a slot each, and on Atari one per episode for its
    # last observation (at most one per step), so 2 * total + 1 slots suffice there.
    rb = ReplayBuffer(min(args.buffer_size, (2 if atari else 1) * args.total_timesteps + 1),
                      obs_shape[1:] if atari else obs_shape, torch.uint8 if atari else torch.float32,
                      obs_shape[0] if atari else 1, device)
    # Everything the loop carries from step to step, in one place: a checkpoint saves it whole.
    loop = SimpleNamespace(global_step=0, grad_step=0, num_resets=0, episode=0, ep_return=0.0, ep_length=0,
                           stats_sum=torch.zeros(len(STATS), N, device=device), stats_count=0,
                           chosen_counts=torch.zeros(N, dtype=torch.long, device=device), checkpointed_at=0,
                           rows={"progress": 0, "evals": 0, "resets": 0})
    if args.resume:  # before anything is written: a checkpoint that cannot be used leaves the folder as it was
        loop = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"), ens, optimizer, rb,
                               args.checkpoint_interval, loop)
    log = RunLog(args, device, loop, {
        "progress": ["global_step", "grad_step", "episodic_return", "episodic_length", "SPS", *STATS, "epsilon",
                     "oldest", *[f"p_select_{k}" for k in range(N)]],
        "evals": ["global_step", "return_mean", "return_std"], "resets": ["global_step", "grad_step", "member"]},
        STATS, f"{args.method} on {args.env} ({args.env_id}{', Atari-100k protocol' if atari else ''}), N={N}, "
        f"RR={args.replay_ratio}, reset depth {args.reset_depth}, device={device}",
        "--hidden-size 64 --batch-size 64 --total-timesteps 100000 (MiniGrid, classic control)")
    checkpoint = os.path.join(log.run_dir, "checkpoint.pt")
    try:
        reset_due(ens, optimizer, loop, args.reset_interval, rr, depth, log)  # a checkpoint is taken before them
        obs, info = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
        lives = info.get("lives")
        while loop.global_step < args.total_timesteps:
            loop.global_step += 1
            t = loop.global_step
            # Alg. 1: every member proposes a_t^i; sample a_t with p_select (Eq. 2); epsilon-greedy around it.
            epsilon = 1.0 if t <= args.learning_starts else linear_schedule(args.start_e, args.end_e,
                                                                           args.exploration_steps, t)
            action, chosen = select_action(ens, obs, epsilon, args.beta, loop.num_resets, num_actions, device)
            if chosen is not None:
                loop.chosen_counts[chosen] += 1
            # Alg. 1: execute a_t, store the transition in D (on Atari a clipped reward, a terminal at each life lost).
            next_obs, reward, terminated, truncated, info = env.step(action)
            learn_reward, terminal = for_learning(reward, terminated, info.get("lives"), lives, atari,
                                                  args.reward_scale)
            rb.add(obs, action, learn_reward, terminal, next_obs, terminated or truncated)
            obs, lives, loop.ep_return, loop.ep_length = (next_obs, info.get("lives"), loop.ep_return + float(reward),
                                                          loop.ep_length + 1)
            # Alg. 1: for j = 1..RR, sample a minibatch and update theta_1..theta_N on it.
            while loop.grad_step < num_updates_due(t, args.learning_starts, rr):
                loop.stats_sum += dqn_update(ens, optimizer, rb.sample(args.batch_size), args.gamma,
                                             args.max_grad_norm)
                loop.stats_count, loop.grad_step = loop.stats_count + 1, loop.grad_step + 1
            # Target networks: every --target-update-interval env steps (SB3's period; Tables 7-8).
            if t > args.learning_starts and t % args.target_update_interval == 0:
                ens.update_targets(args.tau)
            if terminated or truncated:  # a whole game on Atari, never a lost life
                log.episode(loop, {"epsilon": round(epsilon, 6)})
                loop.episode += 1
                obs, info = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
                lives = info.get("lives")
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if t % args.eval_interval == 0 or t == args.total_timesteps:
                start = time.time()
                log.evaluation(loop, evaluate(ens, eval_env, args.eval_episodes, args.eval_epsilon, args.beta,
                                              loop.num_resets, device, args.seed, t), time.time() - start)
            # Checkpoints fall on episode ends, so that a resumed run starts where this one would go on.
            if ((terminated or truncated) and args.checkpoint_interval
                    and t // args.checkpoint_interval > loop.checkpointed_at // args.checkpoint_interval):
                loop.checkpointed_at = t
                save_checkpoint(checkpoint, ens, optimizer, rb, loop, args.checkpoint_buffer == "yes")
            if t == args.total_timesteps and args.save_model:
                save_model(os.path.join(log.run_dir, "model.pt"), ens, args)
            reset_due(ens, optimizer, loop, args.reset_interval, rr, depth, log)
            log.step(loop)
    except KeyboardInterrupt:
        print(f"\ninterrupted; logs so far are in {log.run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        log.close()
    env.close()
    eval_env.close()
    return log.run_dir


def reset_due(ens, optimizer, loop, reset_interval, rr, depth, log):
    """Alg. 1, 'if t % (T_reset / N) == 0: reset theta_k, k <- (k + 1) % N': every reset due by env step t."""
    while loop.num_resets < num_resets_due(loop.global_step, reset_interval, ens.num_members, rr):
        k = oldest_member(loop.num_resets, ens.num_members)  # theta_k: the member reset longest ago
        reset_member(ens, optimizer, k, depth)
        loop.num_resets += 1
        log.reset(loop, k)


# ---------------------------------------------------------------------------------------------
# The edges: arguments, environments, the run folder, logs and checkpoints.
def parse_args(argv=None):
    """The command line (or, with --resume, the run's config.json), the flags left unset given their task's
    defaults (PER_TASK), every value checked: one line, exit 2."""
    p = arguments()
    args = p.parse_args(argv)
    if args.resume:
        args = resumed(p, args, "rde_dqn")
    args.env_id, args.family = resolve_env(args.env, p.error)
    defaults = {name: values[FAMILIES.index(args.family)] for name, values in PER_TASK.items()}
    if args.family == "atari":  # per game: Tables 6 and 7
        game = args.env_id[len("ALE/"):-len("-v5")]
        defaults.update(reset_interval=40_000 if game in RESET_INTERVAL_40K else 80_000,
                        reset_depth=2 if game in RESET_LAST_2 else 1)
    elif args.family == "minigrid" and ("FourRooms" in args.env_id or "SimpleCrossing" in args.env_id):
        defaults["reset_interval"] = 100_000  # Table 8: 1e5 for these, 2e5 for the other tasks
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ["total_timesteps", "batch_size", "buffer_size", "hidden_size", "num_members", "eval_interval",
                 "eval_episodes", "target_update_interval", "exploration_steps"]:
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.replay_ratio > 0:
        p.error(f"--replay-ratio must be > 0, got {args.replay_ratio}")
    if args.reset_interval < 0 or args.learning_starts < 0 or args.checkpoint_interval < 0:
        p.error("--reset-interval, --learning-starts and --checkpoint-interval must be >= 0")
    depth = str(args.reset_depth)
    if depth != "all" and not (depth.isdigit() and 1 <= int(depth) <= NUM_LAYERS):
        p.error(f"--reset-depth must be a number of layers (1-{NUM_LAYERS}) or 'all', got '{depth}'")
    args.reset_depth = depth if depth == "all" else int(depth)
    if not (0 <= args.gamma <= 1 and 0 < args.tau <= 1 and args.max_grad_norm > 0 and args.lr > 0
            and args.reward_scale > 0 and all(math.isfinite(v) for v in (args.lr, args.reward_scale, args.beta))):
        p.error("need 0 <= --gamma <= 1, 0 < --tau <= 1, --max-grad-norm > 0, and finite --lr > 0, --reward-scale > 0 "
                "and --beta")
    if not all(0 <= e <= 1 for e in (args.start_e, args.end_e, args.eval_epsilon)):
        p.error("--start-e, --end-e and --eval-epsilon must lie in [0, 1]")
    if args.threads < 0:
        p.error(f"--threads must be >= 0, got {args.threads}")
    if not 0 <= args.seed < 2**32:
        p.error(f"--seed must lie in [0, 2**32), got {args.seed}")
    args.script, args.method = "rde_dqn", method_name("DQN", args.num_members, args.reset_interval)
    if args.tensorboard:
        try:
            import torch.utils.tensorboard  # noqa: F401
        except ImportError:
            p.error("--tensorboard needs the tensorboard package: pip install tensorboard")
    return args


# The 26 games of Atari-100k and the five MiniGrid tasks of Table 8 (App. B.3 lists SimpleCrossingS9N1 twice; the
# fifth is LavaGapS7).
ATARI_100K = ["Alien", "Amidar", "Assault", "Asterix", "BankHeist", "BattleZone", "Boxing", "Breakout",
              "ChopperCommand", "CrazyClimber", "DemonAttack", "Freeway", "Frostbite", "Gopher", "Hero", "Jamesbond",
              "Kangaroo", "Krull", "KungFuMaster", "MsPacman", "Pong", "PrivateEye", "Qbert", "RoadRunner", "Seaquest",
              "UpNDown"]
MINIGRID_TASKS = ["MiniGrid-GoToDoor-8x8-v0", "MiniGrid-LavaCrossingS9N1-v0", "MiniGrid-SimpleCrossingS9N1-v0",
                  "MiniGrid-FourRooms-v0", "MiniGrid-LavaGapS7-v0"]


def resolve_env(name, error):
    """(gymnasium id, family) of an Atari-100k game (any case, e.g. 'pong', 'Ms Pacman') or any registered ALE id, a
    MiniGrid task (its id or short name, e.g. 'FourRooms') or any gymnasium id with discrete actions ('classic').
    Every ALE id (BreakoutNoFrameskip-v4, ...) names a game whose variants differ only in frame skip and sticky
    actions, which make_env's Atari-100k protocol sets itself: each maps to the game's ALE/<Game>-v5."""
    key = name.lower().replace(" ", "").replace("_", "")
    games = {g.lower(): g for g in ATARI_100K}
    tasks = {**{t.lower(): t for t in MINIGRID_TASKS}, **{t[9:-3].lower(): t for t in MINIGRID_TASKS}}  # FourRooms
    if key in games:
        return f"ALE/{games[key]}-v5", "atari"
    if key in tasks:
        return tasks[key], "minigrid"
    for module in ("ale_py", "minigrid"):  # importing each registers its ids (ALE/..., MiniGrid-...)
        try:
            importlib.import_module(module)
        except ImportError:  # then none of its ids is registered
            pass
    spec = gym.registry.get(name)
    if spec is not None and spec.entry_point == "ale_py.env:AtariEnv":
        v5 = {gym.registry[i].kwargs["game"]: i for i in gym.registry
              if i.startswith("ALE/") and i.endswith("-v5") and gym.registry[i].entry_point == spec.entry_point}
        return v5[spec.kwargs["game"]], "atari"
    if name.startswith("MiniGrid-") and spec is not None:
        return name, "minigrid"
    if spec is not None:
        try:
            env = gym.make(name)
        except Exception as e:  # e.g. an optional dependency of that environment is missing
            error(f"cannot make {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
        if not isinstance(env.action_space, gym.spaces.Discrete):
            error(f"{name} has no discrete action space; DQN needs one")
        if not (isinstance(env.observation_space, gym.spaces.Box) and len(env.observation_space.shape) == 1):
            error(f"{name} has no flat Box observation; use an Atari, MiniGrid or vector-observation task")
        env.close()
        return name, "classic"
    known = [*ATARI_100K, *MINIGRID_TASKS, *(t[9:-3] for t in MINIGRID_TASKS), *gym.registry]
    error(f"unknown environment '{name}'{did_you_mean(name, known)}; an Atari-100k game (e.g. Pong, MsPacman) or "
          f"any ALE id, a MiniGrid task (e.g. FourRooms, MiniGrid-GoToDoor-8x8-v0) or any MiniGrid id, or a "
          f"gymnasium id with discrete actions, e.g. CartPole-v1")


# MiniGrid observation as one flat vector. The image cells are (object, colour, state) indices, scaled by their
# largest values in minigrid.core.constants (OBJECT_TO_IDX 'agent' 10, COLOR_TO_IDX 'grey' 5, STATE 'locked' 2).
# The mission enters as a bag of words over a fixed vocabulary, so GoToDoor's target colour reaches the network.
IMAGE_SCALE = np.array([10.0, 5.0, 2.0], dtype=np.float32)
MISSION_WORDS = ["red", "green", "blue", "purple", "yellow", "grey", "door", "key", "ball", "box", "goal", "lava",
                 "wall", "go", "pick", "open", "put", "next", "get", "avoid", "find", "reach", "unlock", "opening"]


class MiniGridObservation(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (7 * 7 * 3 + 4 + len(MISSION_WORDS),), np.float32)

    def observation(self, obs):
        words = set(obs["mission"].split())
        return np.concatenate([(obs["image"] / IMAGE_SCALE).ravel(), np.eye(4)[obs["direction"]],
                               [w in words for w in MISSION_WORDS]]).astype(np.float32)


def make_env(env_id, family):
    if family == "atari":  # the Atari-100k protocol (Table 7): no sticky actions, 30 no-ops, 108k-frame cap
        import ale_py  # noqa: F401  (registers the ALE ids)
        env = gym.make(env_id, frameskip=1, repeat_action_probability=0.0, full_action_space=False,
                       max_num_frames_per_episode=108_000)
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True,
                                              terminal_on_life_loss=False)  # life loss: for learning only, in main
        return gym.wrappers.FrameStackObservation(env, 4)  # padding: the reset frame, as ReplayBuffer rebuilds it
    if family == "minigrid":
        import minigrid  # noqa: F401
        return MiniGridObservation(gym.make(env_id, max_steps=100))  # Table 8: at most 100 steps
    return gym.make(env_id)  # classic control: flat observations as they are


def for_learning(reward, terminated, lives, prev_lives, atari, reward_scale):
    """What the learner sees of a step: on Atari the reward clipped to [-1, 1] and a terminal at each life lost
    (Table 7), while episodes, returns and the environment stay whole games; elsewhere the reward times
    --reward-scale (MiniGrid: App. B.3's R_1 = 10), while returns are logged on the task's own scale."""
    if not atari:
        return float(reward) * reward_scale, bool(terminated)
    return float(np.clip(reward, -1.0, 1.0)), bool(terminated or (lives is not None and lives < prev_lives))


def episode_seed(*keys):
    """The environment seed of one episode, from (run seed, 0 = training / 1 = evaluation, index...):
    every episode is seeded, so a resumed run meets the same episodes as an uninterrupted one."""
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


def save_checkpoint(path, ens, optimizer, rb, loop, with_buffer):
    """The whole run state, written to a temporary file and renamed: the previous checkpoint stays whole until
    this one is."""
    state = {"script": "rde_dqn", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizer": optimizer.state_dict(), "loop": vars(loop),
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # copies of the filled slots: a slice would be saved with the whole capacity behind it
             "buffer": {**{name: getattr(rb, name)[:rb.size].to("cpu", copy=True) for name in rb.TENSORS},
                        "pos": rb.pos, "new_episode": rb.new_episode, "newest": rb.newest} if with_buffer else None}
    with open(path + ".tmp", "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)


def load_checkpoint(path, ens, optimizer, rb, checkpoint_interval, fresh):
    """Restore a checkpoint into freshly built objects; returns the loop state. Exits with one line
    if the file is missing, truncated, corrupt, or from another script or ensemble size."""
    state = read_checkpoint(path, "rde_dqn", ens.num_members, checkpoint_interval)
    if set(state.get("loop") or {}) != set(vars(fresh)):  # the loop state `fresh` is what this version's main carries
        usage_error(f"{path} was written by another version of rde_dqn.py (its loop state differs); resume it "
                    f"with that version")
    try:
        ens.load_state_dict(state["ensemble"])
        optimizer.load_state_dict(state["optimizer"])
        buffer = state["buffer"]
        if buffer is not None:
            rb.size = len(buffer["frames"])
            for name in rb.TENSORS:
                getattr(rb, name)[:rb.size] = buffer[name]
            rb.pos, rb.new_episode, rb.newest = buffer["pos"], buffer["new_episode"], buffer["newest"]
    except (RuntimeError, KeyError, ValueError) as e:
        usage_error(f"{path} does not fit the run's config ({str(e).splitlines()[0]})")
    random.setstate(state["rng"]["python"])
    np.random.set_state(state["rng"]["numpy"])
    torch.set_rng_state(state["rng"]["torch"])
    if state["rng"]["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    device = fresh.stats_sum.device
    return SimpleNamespace(**{k: v.to(device) if torch.is_tensor(v) else v for k, v in state["loop"].items()})


def save_model(path, ens, args):
    torch.save({"ensemble": ens.state_dict(), "config": vars(args)}, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: never a half-written model.pt


# ----------------------------------------------------------------------------- the same in every script
class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit status 2 (argparse's)
        self.exit(2, f"{self.prog}: error: {message}\n")


def usage_error(message):
    """Bad input found after parsing (a run folder, a checkpoint): one line and exit status 2, as argparse's."""
    Parser(prog=os.path.basename(__file__)).error(message)


def integer(text):
    """argparse type of a count, written 1000000, 1_000_000 or 1e6 (as the paper's tables write it)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid count: '{text}'") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"not a whole number: '{text}'")
    return int(value)


def ratio(text):
    """argparse type of the replay ratio: a decimal (0.5) or a fraction (1/3)."""
    try:
        return float(Fraction(text))
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"invalid ratio: '{text}'") from None


def method_name(base, num_members, reset_interval):
    """Sec. 4.1's methods as flag settings: X (one member, no resets), SR+X (one member, resets), RDE+X
    (N members, resets); N members without resets is the ablation of Sec. 4.3, 'RDE+X (no reset)'."""
    if num_members == 1:
        return f"SR+{base}" if reset_interval > 0 else base
    return f"RDE+{base}" if reset_interval > 0 else f"RDE+{base} (no reset)"


def did_you_mean(name, candidates):
    """' (did you mean A, B?)' with the closest of the candidates, or '' when none is close."""
    close = difflib.get_close_matches(name, list(dict.fromkeys(candidates)), n=3, cutoff=0.75)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def resumed(p, args, script):
    """--resume: the run's own config.json; flags added since the run was started take their defaults, and only
    --cuda and --progress-bar come from the command line."""
    try:
        with open(os.path.join(args.resume, "config.json")) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        p.error(f"--resume {args.resume}: cannot read its config.json ({type(e).__name__})")
    if not isinstance(config, dict) or config.get("script") != script:
        p.error(f"--resume {args.resume}: not a run of {script}.py")
    defaults = vars(p.parse_args([]))
    for key in ["env", "seed", "total_timesteps", "num_members", "replay_ratio", "reset_interval"]:  # every run's
        if key not in config:
            p.error(f"--resume {args.resume}: its config.json lacks '{key}'; a default would change the run")
    for action in p._actions:  # every value as its flag would take it
        value, fits = config.get(action.dest), True
        if value is None or action.dest == "help":
            continue
        if isinstance(action.default, bool) or action.type is None:  # an untyped flag may be resolved to a number
            fits = isinstance(value, bool) if isinstance(action.default, bool) else type(value) in (str, int, float)
        else:
            try:
                fits = not isinstance(value, bool) and action.type(str(value)) == value
            except (argparse.ArgumentTypeError, ValueError):
                fits = False
        if not fits or (action.choices and value not in action.choices):
            p.error(f"--resume {args.resume}: its config.json gives {action.dest} as {value!r}, which "
                    f"{action.option_strings[0]} does not take")
    values = {**defaults, **config}
    values.update(resume=args.resume, cuda=args.cuda, progress_bar=args.progress_bar)
    values.pop("device", None)
    return argparse.Namespace(**values)


RUN_FILES = ["config.json", "progress.csv", "evals.csv", "resets.csv", "checkpoint.pt", "model.pt"]


def claim_run_dir(args, device):
    """The run folder, locked for this process (a lock the system drops when the process ends, however it ends).
    A new run never takes a folder holding another run's logs (one line) unless --overwrite, which removes them;
    then config.json is written. Returns the folder and its lock."""
    run_dir = args.resume or args.log_dir or os.path.join(
        "runs", f"{args.env.replace('/', '-')}__{args.exp_name}__{args.seed}__{int(time.time())}")
    try:
        os.makedirs(run_dir, exist_ok=True)
        lock = os.open(run_dir, os.O_RDONLY)  # the folder itself, so that the lock writes nothing into it
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        usage_error(f"{run_dir} is in use by another run that is still going")
    except OSError as e:
        usage_error(f"cannot use {run_dir} as a run folder ({e.strerror})")
    if not args.resume:
        found = sorted(f for f in os.listdir(run_dir) if f in RUN_FILES or f.startswith("events.out.tfevents."))
        if found and not args.overwrite:
            usage_error(f"{run_dir} holds another run's logs ({', '.join(found)}); pass another --log-dir, "
                        f"--resume {run_dir} to continue that run, or --overwrite to replace it")
        for f in found:
            os.remove(os.path.join(run_dir, f))
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump({**vars(args), "device": str(device)}, f, indent=2)
    return run_dir, lock


def read_checkpoint(path, script, num_members, checkpoint_interval):
    """A checkpoint of this script and ensemble size, or one line saying why not (exit 2)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)  # our own file; RNG states stay on CPU
    except FileNotFoundError:
        run_dir = os.path.dirname(path)
        usage_error(f"{run_dir} has no checkpoint to resume from: it was run with --checkpoint-interval 0"
                    if checkpoint_interval == 0 else
                    f"{run_dir} has no checkpoint yet: the first is written at the first episode end after step "
                    f"{checkpoint_interval} (--checkpoint-interval), which the run did not reach; start it again")
    except Exception as e:
        usage_error(f"cannot read {path}: truncated or corrupt ({type(e).__name__})")
    if not isinstance(state, dict) or state.get("script") != script:
        usage_error(f"{path} was not written by {script}.py")
    if state["num_members"] != num_members:
        usage_error(f"{path} holds {state['num_members']} members, the run's config {num_members}")
    return state


class RunLog:
    """What a run writes as it goes: progress.csv (a row per training episode), evals.csv and resets.csv, every row
    flushed as written; TensorBoard scalars (--tensorboard); the progress bar and the lines printed above it. On
    --resume each CSV is cut, atomically, to the rows the checkpoint counts (loop.rows, kept here)."""

    def __init__(self, args, device, loop, fields, stats, title, quick_run):
        self.stats, self.quick_run, self.files, self.writers, self.tb = stats, quick_run, {}, {}, None
        self.run_dir, self.lock = claim_run_dir(args, device)
        paths, kept = {name: os.path.join(self.run_dir, name + ".csv") for name in fields}, {}
        for name, path in paths.items() if args.resume else []:  # every log is checked before any is cut
            try:
                with open(path, newline="") as f:
                    kept[name] = f.readlines()[:loop.rows[name] + 1]
            except OSError as e:
                usage_error(f"cannot read {path} ({e.strerror}): the run's logs are incomplete")
            if len(kept[name]) < loop.rows[name] + 1 or not kept[name][-1].endswith("\n"):
                usage_error(f"{path} holds fewer rows than its checkpoint counts ({loop.rows[name]}): it was cut or "
                            f"replaced; start the run again in another folder")
        for name, columns in fields.items():
            path = paths[name]
            if args.resume:
                with open(path + ".tmp", "w", newline="") as f:
                    f.writelines(kept[name])
                os.replace(path + ".tmp", path)  # atomic: the whole log or the cut one, never half of it
            self.files[name] = open(path, "a" if args.resume else "w", newline="")
            self.writers[name] = csv.DictWriter(self.files[name], fieldnames=columns)
            if not args.resume:
                self.writers[name].writeheader()
                self.files[name].flush()
        if args.tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(self.run_dir, purge_step=loop.global_step + 1 if args.resume else None)
        print(f"{title}; {'resuming at step %d in' % loop.global_step if args.resume else 'logging to'} {self.run_dir}",
              file=sys.stderr, flush=True)  # on its own line, before the bar
        from tqdm import tqdm
        self.bar = tqdm(total=args.total_timesteps, initial=loop.global_step, disable=not args.progress_bar,
                        unit="step", mininterval=1.0)
        self.total, self.eval_seconds, self.first_update = args.total_timesteps, 0.0, None
        self.cpu, self.threads = device.type == "cpu", Threads(args.threads)
        keep_freed_memory()
        self.last_row = (time.time(), loop.global_step, 0.0)  # (time, env step, eval seconds): SPS since then

    def write(self, loop, name, row):
        self.writers[name].writerow(row)
        self.files[name].flush()
        loop.rows[name] += 1
        for key, value in row.items() if self.tb and name != "resets" else []:
            if key not in ("global_step", "grad_step") and isinstance(value, (int, float)):
                group = "eval" if name == "evals" else "losses" if key in self.stats else "charts"
                self.tb.add_scalar(f"{group}/{key}", value, loop.global_step)

    def rate(self, since, step):
        """Env steps per second since `since` (time, env step, eval seconds), evaluation time left out."""
        return (step - since[1]) / max(time.time() - since[0] - (self.eval_seconds - since[2]), 1e-9)

    def episode(self, loop, extra):
        """The progress.csv row of the episode that ended: its return, the mean update stats, the members chosen;
        then the sums start again for the next one."""
        counts, step = loop.chosen_counts.tolist(), loop.global_step
        row = {"global_step": step, "grad_step": loop.grad_step, "episodic_return": loop.ep_return,
               "episodic_length": loop.ep_length, "SPS": round(self.rate(self.last_row, step), 1),
               "oldest": oldest_member(loop.num_resets, len(counts)), **extra,
               **{f"p_select_{k}": c / sum(counts) if sum(counts) else "" for k, c in enumerate(counts)}}
        means = (loop.stats_sum / loop.stats_count).tolist() if loop.stats_count else []  # [stats, N]
        for name, values in zip(self.stats, means):
            for k, value in enumerate(values):  # read for this row anyway: checked here, no sync of its own
                if not math.isfinite(value):
                    self.stop(loop, f"member {k}'s {name} ({value})")
            row[name] = sum(values) / len(values)
        self.write(loop, "progress", row)
        self.bar.set_postfix(ret=f"{loop.ep_return:.1f}", resets=loop.num_resets, refresh=False)
        self.last_row = (time.time(), step, self.eval_seconds)
        self.threads.fit()
        loop.stats_sum.zero_()
        loop.chosen_counts.zero_()
        loop.stats_count, loop.ep_return, loop.ep_length = 0, 0.0, 0

    def stop(self, loop, what):
        """A value that is not finite ends the run: one line, exit status 1; its logs and last checkpoint stay."""
        self.bar.close()
        sys.exit(f"step {loop.global_step}: {what} is not finite: the training diverged (a smaller --lr?); its logs "
                 f"and its last checkpoint are kept in {self.run_dir}")

    def evaluation(self, loop, row, seconds):
        self.write(loop, "evals", {"global_step": loop.global_step, **row})
        self.eval_seconds += seconds
        self.bar.write(f"step {loop.global_step}: eval " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()))

    def reset(self, loop, member):
        self.write(loop, "resets", {"global_step": loop.global_step, "grad_step": loop.grad_step, "member": member})
        self.bar.write(f"step {loop.global_step}: reset member {member}")

    def step(self, loop):
        """The bar moves on; 100 env steps after this process's first update, what the rest of the run costs (paper
        scale on a CPU takes weeks, benchmarks/throughput.py times Table 4's step: then it says what to do)."""
        self.bar.update(1)
        if self.first_update is None and loop.grad_step:
            self.first_update = (time.time(), loop.global_step, self.eval_seconds)
        elif self.first_update and loop.global_step == self.first_update[1] + 100:
            rate, left = self.rate(self.first_update, loop.global_step), self.total - loop.global_step
            hint = f"; paper scale needs a GPU (--cuda), or a quick CPU run: {self.quick_run}"
            self.bar.write(f"{rate:.1f} env steps/s after the first updates: the remaining {left} steps take about "
                           f"{left / rate / 3600:.1f} h" + (hint if left / rate > 86400 and self.cpu else ""))

    def close(self):
        os.close(self.lock)
        self.bar.close()
        for f in self.files.values():
            f.close()
        if self.tb:
            self.tb.close()


def keep_freed_memory():
    """glibc hands a freed block over 128 KiB back to the system, and the next update takes it again at a page fault
    per 4 KiB: half a million faults in a 2,200-step MiniGrid run at N = 2, a tenth of its time (docs/speed.md).
    Kept instead: blocks under 32 MiB come from the heap, whose free top goes back only past 256 MiB. Linux (glibc)
    only; True where it was set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        return libc.mallopt(-3, 32 << 20) == 1 and libc.mallopt(-1, 256 << 20) == 1  # M_MMAP_, M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # a libc without mallopt
        return False


class Threads:
    """torch's CPU threads, as many as the cores other processes leave free: /proc/stat's busy ticks since the last
    look, less this process's own CPU time (at most torch's default). One thread per core, torch's way, spins waiting
    for a core another busy process holds: 11x slower beside one on 2 cores (docs/speed.md). The count does not
    change a run's numbers (the same logs with 1 and 2 threads). --threads N or OMP_NUM_THREADS fix it instead."""

    DEFAULT = torch.get_num_threads()  # torch's own count, read at import: a run may have changed it since

    def __init__(self, threads):
        env = os.environ.get("OMP_NUM_THREADS", "")
        self.fixed, self.cores, self.last = threads or (int(env) if env.isdigit() else 0), self.DEFAULT, None
        torch.set_num_threads(self.fixed or self.cores)
        if not self.fixed and os.path.exists("/proc/stat"):
            self.last = self.read()
            time.sleep(0.5)
            self.fit()

    @staticmethod
    def read():
        with open("/proc/stat") as f:
            ticks = [int(v) for v in f.readline().split()[1:]]  # all cores: user nice system idle iowait ...
        return sum(ticks), ticks[3] + ticks[4], sum(os.times()[:2])  # ticks, idle ticks, own CPU seconds

    def fit(self):
        if self.last is None:
            return
        now = self.read()
        total, idle, own = (a - b for a, b in zip(now, self.last))
        hz = os.sysconf("SC_CLK_TCK")
        seconds = total / hz / (os.cpu_count() or 1)  # wall time since the last look
        if seconds < 0.5:  # a few clock ticks tell nothing: the next look is longer
            return
        self.last = now
        others = ((total - idle) / hz - own) / seconds  # cores that other processes keep busy
        # One thread too many spins against the busy process and starves it (which hides it); one too few costs at
        # most 1.5x: a process keeping over a quarter of a core busy costs a thread.
        torch.set_num_threads(max(1, min(self.cores, self.cores - math.ceil(others - 0.25))))


if __name__ == "__main__":
    main()
