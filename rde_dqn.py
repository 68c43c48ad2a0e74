"""RDE+DQN: Reset with Deep Ensemble agents on top of DQN, for MiniGrid and Atari-100k.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep Ensemble Agents", NeurIPS
2023. N DQN agents share one replay buffer, are reset one at a time (Sec. 3.1) and are composed into the single agent
that acts: with probability epsilon a random action, otherwise each member's greedy action is scored by the Q-network
of the member reset longest ago and one is sampled by Eq. 2 (Sec. 3.2). Algorithm 1 is the training loop in `main`.
The RDE section (selection_probs, draw_member, num_updates_due, num_resets_due, members_due, oldest_member) lifts
out whole into a single-agent codebase: docs/porting.md.

    python rde_dqn.py --env MiniGrid-FourRooms-v0 --replay-ratio 0.5          # RDE+DQN (N=2)
    python rde_dqn.py --env Pong --replay-ratio 4 --num-members 1            # SR+DQN
    python rde_dqn.py --env Pong --num-members 1 --reset-interval 0          # DQN
"""
import argparse
import csv
import difflib
import fcntl
import json
import math
import os
import random
import signal
import sys
import time
from fractions import Fraction
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.optim.adam import adam  # torch.optim.Adam's functional form
from tqdm import tqdm

# The defaults that differ by task family (Atari-100k: Table 7, MiniGrid: Table 8, classic control: ours, for quick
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
NUM_LAYERS = 5  # both Q-networks: Nature CNN (3 conv + 2 linear) for Atari, 5-layer MLP otherwise (Sec. 4.1)
STATS = ["q_loss", "q_value"]  # dqn_update's, per member, in progress.csv


def arguments():
    """Every flag with its default (a None one: its task family's, PER_TASK) and, in its type, the values it takes."""
    p = Parser(prog="rde_dqn.py", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
               description=__doc__.split("\n\n")[0] + " A None default is the task family's (docs/rde_dqn.md).")
    on_off, positive = argparse.BooleanOptionalAction, number(float, 0, above=True)
    count, size, fraction = number(int, 0), number(int, 1), number(float, 0, 1)  # >= 0, >= 1, in [0, 1]
    g = p.add_argument_group("experiment").add_argument
    g("--env", "--env-id", dest="env", default="MiniGrid-FourRooms-v0", help="Atari-100k game (Pong, MsPacman, ...) "
      "or ALE id; MiniGrid task (Table 8) or id; or a gymnasium id with discrete actions (CartPole-v1)")
    g("--exp-name", default="rde_dqn", help="name used in the default run folder")
    g("--seed", type=number(int, 0, 2**32 - 1), default=1, help="seed of python, numpy, torch and the environment")
    g("--cuda", action=on_off, default=True, help="use CUDA if available")
    g("--torch-deterministic", action=on_off, default=True, help="set torch.backends.cudnn.deterministic")
    g("--total-timesteps", type=size, default=None, help="environment steps")
    g = p.add_argument_group("DQN (defaults: Table 7 for Atari-100k, Table 8 for MiniGrid)").add_argument
    g("--learning-starts", type=count, default=None, help="initial random steps")
    g("--batch-size", type=size, default=None, help="minibatch size")
    g("--buffer-size", type=size, default=None, help="replay buffer capacity")
    g("--gamma", type=fraction, default=0.99, help="discount factor")
    g("--tau", type=number(float, 0, 1, above=True), default=None, help="Polyak weight, 1: hard copy")
    g("--target-update-interval", type=size, default=None, help="env steps between target updates")
    g("--lr", type=positive, default=None, help="learning rate")
    g("--optimizer", choices=["adam", "rmsprop"], default=None, help="optimizer")
    g("--max-grad-norm", type=positive, default=10.0, help="clip each member's gradient norm (Table 7)")
    g("--reward-scale", type=positive, default=None, help="factor on the learner's reward (not the logged returns)")
    g("--hidden-size", type=size, default=None, help="hidden units (CNN: 1 layer, MLP: 4)")
    g("--start-e", type=fraction, default=None, help="initial epsilon")
    g("--end-e", type=fraction, default=None, help="final epsilon")
    g("--exploration-steps", type=size, default=None, help="env steps of linear epsilon decay, from step 0")
    g = p.add_argument_group("RDE (defaults: Tables 6-8)").add_argument
    g("--num-members", type=size, default=2, help="ensemble size N (1 = DQN or SR+DQN)")
    g("--replay-ratio", type=positive, default=1.0, help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g("--reset-interval", type=count, default=None, help="T_reset in gradient steps of one member; resets are "
      "T_reset/(N*RR) env steps apart; 0 = never")
    g("--reset-depth", type=lambda d: int(d) if d.isdigit() else d, choices=[*range(1, NUM_LAYERS + 1), "all"],
      default=None, help="final layers to re-draw")
    g("--beta", type=number(), default=50.0, help="action-select coefficient of Eq. 2")
    g = p.add_argument_group("evaluation, logging and checkpoints (ours: the paper does not give them)").add_argument
    g("--eval-interval", type=size, default=None, help="env steps between evaluations")
    g("--eval-episodes", type=size, default=10, help="episodes (whole games on Atari) per evaluation")
    g("--eval-epsilon", type=fraction, default=0.001, help="epsilon of the evaluated composite agent")
    g("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g("--progress-bar", action=on_off, default=True, help="show a progress bar")
    g("--threads", type=count, default=0, help="torch's CPU threads; 0: as many as the cores other processes leave "
      "free, looked at again at every progress row (OMP_NUM_THREADS, where set, fixes the count)")
    g("--checkpoint-interval", type=count, default=None, help="env steps between checkpoints, each at the next "
      "episode end (a whole game on Atari); 0 = none")
    g("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR from its checkpoint, with its "
      "own command line (config.json's argv); only --cuda and --progress-bar may be given beside it")
    return p


# ---------------------------------------------------------------------------------------------
# Networks, batched over the ensemble: every parameter has the member as dim 0, one kernel per layer for all members.
# `init_member` draws the layers from the output backwards: re-drawing the last d draws what a fresh build draws first.
class EnsembleLinear(nn.Module):
    """A linear layer per member: y[k] = x[k] @ W[k] + b[k]; x may omit the member dim."""

    def __init__(self, num_members, in_features, out_features):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_features))

    def forward(self, x):
        if x.dim() == 2:  # an input shared by all members: [B, in] seen as [N, B, in], without a copy
            x = x.expand(self.weight.shape[0], *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)  # one fused batched matmul for all members


class EnsembleConv2d(nn.Module):
    """A conv layer per member, one grouped convolution: [B, N*in or in (shared), H, W] -> [B, N*out, H', W']."""

    def __init__(self, num_members, in_channels, out_channels, kernel_size, stride):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(num_members, out_channels))
        self.stride = stride

    def forward(self, x):
        N, _, in_channels = self.weight.shape[:3]
        groups = N if x.shape[1] == N * in_channels else 1  # a shared input feeds all N filter banks at once
        return F.conv2d(x, self.weight.flatten(0, 1), self.bias.flatten(), self.stride, groups=groups)


class QNetwork(nn.Module):
    """N Q-networks: obs [B, ...] -> Q [N, B, A]; Table 7's Nature CNN on Atari, else a 5-layer MLP (Sec. 4.1)."""

    def __init__(self, N, obs_shape, num_actions, hidden, cnn):
        super().__init__()
        self.cnn = cnn
        convs = [EnsembleConv2d(N, *conv) for conv in [(obs_shape[0], 32, 8, 4), (32, 64, 4, 2), (64, 64, 3, 1)] if cnn]
        sizes = [64 * 7 * 7, hidden, num_actions] if cnn else [obs_shape[0], *[hidden] * 4, num_actions]
        self.layers = nn.ModuleList(convs + [EnsembleLinear(N, i, o) for i, o in zip(sizes[:-1], sizes[1:])])

    def forward(self, obs):
        *hidden, output = self.layers  # a list (slicing a ModuleList builds a new one, each call)
        x = obs.float() / 255.0 if self.cnn else obs
        if self.cnn:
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
        self.q, self.q_target = (QNetwork(num_members, obs_shape, num_actions, hidden, cnn) for _ in range(2))
        self.q_target.requires_grad_(False)
        for k in range(num_members):
            self.init_member(k, NUM_LAYERS)

    @torch.no_grad()
    def init_member(self, k, depth):
        """Draw the last `depth` layers of member k afresh (output layer first) and copy them to its target."""
        for layer, target in zip(self.q.layers[::-1][:depth], self.q_target.layers[::-1][:depth]):
            bound = 1 / math.sqrt(layer.weight[k].numel() // layer.bias[k].numel())  # nn.Linear's and nn.Conv2d's init
            for t, s in zip(target.parameters(), layer.parameters()):  # weight, then bias
                s[k].uniform_(-bound, bound)  # in place: the optimizer keeps holding this tensor
                t[k] = s[k]

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in zip(self.q_target.parameters(), self.q.parameters()):
            target.lerp_(source, tau)  # tau = 1: lerp_ returns `source` exactly (a hard copy)


class EnsembleAdam:
    """torch.optim.Adam over parameters whose dim 0 is the member, with a step count per member of every parameter, so
    that `reset_member` can give one member (in all parameters or some) a fresh Adam's state. A step is one call of
    torch's fused Adam (public functional form) over all members' slices: views made once, the gradients kept."""

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-8):
        self.params, self.lr, self.betas, self.eps = list(params), lr, betas, eps
        for p in self.params:
            p.grad = torch.zeros_like(p)
        self.state = {p: dict(step=torch.zeros(p.shape[0], device=p.device),  # float32 counts, as torch's Adam
                              exp_avg=torch.zeros_like(p), exp_avg_sq=torch.zeros_like(p)) for p in self.params}
        def views(tensors):  # member k of parameter j
            return [t for x in tensors for t in x.unbind(0)]
        self.slices = [views(self.params), views(p.grad for p in self.params),
                       *[views(self.state[p][key] for p in self.params) for key in ("step", "exp_avg", "exp_avg_sq")]]

    def zero_grad(self):
        for p in self.params:
            p.grad.zero_()

    @torch.no_grad()
    def step(self):
        param, grad, step, exp_avg, exp_avg_sq = self.slices
        adam(param, grad, exp_avg, exp_avg_sq, [], step, fused=True, amsgrad=False, beta1=self.betas[0],
             beta2=self.betas[1], lr=self.lr, weight_decay=0.0, eps=self.eps, maximize=False)

    @torch.no_grad()
    def reset_member(self, k, params=None):
        """Member k's state in `params` (default: all) becomes a fresh Adam's: moments and step count 0."""
        for p in self.params if params is None else params:
            for value in self.state[p].values():
                value[k] = 0

    def state_dict(self):
        return [self.state[p] for p in self.params]

    @torch.no_grad()
    def load_state_dict(self, saved):  # in place, on the parameters' device: the step's views stay valid
        for p, state in zip(self.params, saved, strict=True):
            for key, value in self.state[p].items():
                value.copy_(state[key])


# ---------------------------------------------------------------------------------------------
# Replay buffer: single frames stored once, on the training device. Slot i holds the newest frame of s_t, a_t, the
# clipped reward and the learning terminal; s_{t+1} is slot i + 1; an episode's last observation takes a slot that
# starts no transition. Stacks are rebuilt at sampling, repeating an episode's first frame before its start
# (FrameStackObservation's padding). Vectors (stack 1) keep s_{t+1} in slot i (next_frames): any slot can be drawn.
class ReplayBuffer:
    TENSORS = ["frames", "next_frames", "action", "reward", "terminal", "first", "valid"]  # what a checkpoint keeps

    def __init__(self, capacity, frame_shape, dtype, stack, device):
        frame = math.prod(frame_shape) * dtype.itemsize
        check_memory(capacity * (frame * (1 + (stack == 1)) + 8 + 4 + 4 + 1 + 1), device)  # the tensors below, per slot
        self.frames = torch.zeros(capacity, *frame_shape, dtype=dtype, device=device)
        self.next_frames = torch.zeros(capacity if stack == 1 else 0, *frame_shape, dtype=dtype, device=device)
        self.action = torch.zeros(capacity, dtype=torch.long, device=device)
        self.reward, self.terminal = torch.zeros(capacity, device=device), torch.zeros(capacity, device=device)
        self.first = torch.zeros(capacity, dtype=torch.bool, device=device)  # slot starts an episode
        self.valid = torch.zeros(capacity, dtype=torch.bool, device=device)  # slot starts a stored transition
        self.capacity, self.stack, self.size, self.pos, self.new_episode, self.newest = capacity, stack, 0, 0, True, 0

    def _write_frame(self, obs, first):
        j = self.pos
        self.frames[j], self.first[j] = torch.as_tensor(obs[-1] if self.stack > 1 else obs), first
        self.valid[j:j + self.stack] = False  # slot j and the slots whose stacks needed its old frame
        self.valid[:max(0, j + self.stack - self.capacity)] = False  # (the same, past the end of the ring)
        self.pos, self.size = (j + 1) % self.capacity, min(self.size + 1, self.capacity)

    def add(self, obs, action, reward, terminal, next_obs, episode_end):
        if self.stack == 1:
            i, self.pos, self.size = self.pos, (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)
            self.frames[i], self.next_frames[i] = torch.as_tensor(obs), torch.as_tensor(next_obs)
        else:
            if self.new_episode:
                self._write_frame(obs, first=True)
            i = (self.pos - 1) % self.capacity  # the slot of obs
            self._write_frame(next_obs, first=False)
            self.valid[i], self.newest, self.new_episode = True, i, episode_end
        self.action[i], self.reward[i], self.terminal[i] = int(action), float(reward), float(terminal)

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
        # Uniform over valid slots without a host sync: the first valid one of `tries` uniform draws. Few are invalid
        # (one per episode, `stack` at the write position): all miss with probability (invalid fraction)^16.
        cand = torch.randint(0, self.size, (tries, batch_size), device=self.frames.device)
        ok = self.valid[cand]
        idx = cand.gather(0, ok.byte().argmax(dim=0, keepdim=True)).squeeze(0)
        idx = torch.where(ok.any(dim=0), idx, self.newest)  # (those take the newest transition)
        obs, next_obs = (self.frames[self._stack(i)] for i in (idx, (idx + 1) % self.capacity))
        return obs, self.action[idx], self.reward[idx], next_obs, self.terminal[idx]


# ---------------------------------------------------------------------------------------------
# RDE: the selection of Eq. 2 and the reset schedule of Alg. 1 (Sec. 3), as pure functions of plain values (tensors
# and counts) that batched or per-member code calls alike: this section lifts out whole (docs/porting.md).
def selection_probs(q_values, beta):
    """p_select of Eq. 2 over the last dim (the N proposals): softmax(beta * Q / max|Q|). Departs from the printed
    temperature beta / max Q, which scales with Q, flips sign when max Q < 0 and divides by zero at beta = 0
    (docs/departures.md); over max|Q| (Eq. 3's absolute value) it is scale-free, order-preserving and finite."""
    scale = q_values.abs().amax(dim=-1, keepdim=True).clamp_min(torch.finfo(q_values.dtype).tiny)
    return torch.softmax(beta * (q_values / scale), dim=-1)


def draw_member(p_select, resets_done, generator=None):
    """The member whose proposal acts (Sec. 3.2), drawn from p_select [N]: uniform before the first reset (no member is
    older) or if a critic diverged to NaN (the loop then stops the run). Returns the p_select used [N] and index [1]."""
    p_select = torch.where(p_select.isfinite().all() & (resets_done > 0), p_select, 1 / p_select.shape[-1])
    return p_select, torch.multinomial(p_select, 1, generator=generator)


def num_updates_due(env_steps_done, learning_starts, replay_ratio):
    """Gradient steps owed once env_steps_done env steps are done (1 after the first; CleanRL's global_step + 1): RR
    per step once learning starts (Alg. 1), exact for any ratio (1/3, given as 0.333..., owes 1e5 in 3e5 steps)."""
    from fractions import Fraction  # here, so that the section needs no import but torch's
    rr = Fraction(replay_ratio).limit_denominator(10**6)
    return max(0, (env_steps_done - learning_starts) * rr.numerator // rr.denominator)


def num_resets_due(env_steps_done, reset_interval, num_members, replay_ratio):
    """Resets owed once env_steps_done env steps are done: one every T_reset / (N * RR) env steps from step 0
    (Sec. 4.1: T_reset counts gradient steps of one member), exact as num_updates_due. reset_interval 0: never."""
    from fractions import Fraction
    rr = Fraction(replay_ratio).limit_denominator(10**6)
    return env_steps_done * num_members * rr.numerator // (rr.denominator * reset_interval) if reset_interval else 0


def members_due(env_steps_done, resets_done, reset_interval, num_members, replay_ratio):
    """Alg. 1's 'if t % (T_reset / N) == 0: reset theta_k, k <- (k + 1) % N': the members to reset now, in order,
    after resets_done resets; the j-th reset (from 0) renews member j % N, the oldest one."""
    due = num_resets_due(env_steps_done, reset_interval, num_members, replay_ratio)
    return [j % num_members for j in range(resets_done, due)]


def oldest_member(resets_done, num_members):
    """The member reset longest ago (Sec. 3.2), whose critic scores the proposals: after the j-th reset it is j % N."""
    return resets_done % num_members


# ----------------------------------------------------------- the RDE section at work on this script's ensemble and loop
def reset_member(ens, optimizer, k, depth):
    """Alg. 1, 'Reset theta_k' to a depth (Sec. 4.1): member k's last `depth` layers, target and optimizer state."""
    ens.init_member(k, depth)
    optimizer.reset_member(k, [p for layer in ens.q.layers[::-1][:depth] for p in layer.parameters()])


def reset_due(ens, optimizer, loop, reset_interval, replay_ratio, depth, log):
    """Every reset due by env step loop.global_step (members_due), each logged."""
    for k in members_due(loop.global_step, loop.num_resets, reset_interval, ens.num_members, replay_ratio):
        reset_member(ens, optimizer, k, depth)
        loop.num_resets += 1
        log.write(loop, "resets", {"global_step": loop.global_step, "grad_step": loop.grad_step, "member": k},
                  f"reset member {k}")


@torch.no_grad()
def composite_action(ens, obs, beta, num_resets, generator=None):
    """Alg. 1 for DQN: each member's greedy a^i, scored by the oldest member's Q, one drawn with p_select (Eq. 2)."""
    q = ens.q(obs).squeeze(1)  # [N, A]: one batched forward gives every member's Q
    proposals = q.argmax(dim=-1)  # [N]
    if ens.num_members == 1:  # p_select = [1]: the one proposal is the action, nothing to draw
        return proposals, torch.zeros(1, dtype=torch.long, device=q.device)
    q_oldest = q[oldest_member(num_resets, ens.num_members), proposals]  # [N]: the oldest's Q of each proposal
    _, chosen = draw_member(selection_probs(q_oldest, beta), num_resets, generator)
    return proposals[chosen], chosen


def select_action(ens, obs, epsilon, beta, num_resets, num_actions, device, rng=np.random, generator=None):
    """Epsilon-greedy around the composite agent: (action, chosen member); a random action involves no member (None)."""
    if rng.random() < epsilon:
        return int(rng.randint(num_actions)), None
    action, chosen = composite_action(ens, torch.as_tensor(obs, device=device)[None], beta, num_resets, generator)
    return action.tolist()[0], chosen  # the action's copy to the host: the step's one sync


def linear_schedule(start_e, end_e, duration, t):
    """Epsilon after t env steps: linear from start_e to end_e over `duration` steps (Tables 7-8)."""
    frac = min(t / duration, 1.0)
    return (1 - frac) * start_e + frac * end_e  # exactly end_e from `duration` on


# ---------------------------------------------------------------------------------------------
# DQN's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N'): one optimizer
# (EnsembleAdam above, or Table 8's RMSprop), losses [N] (one per member), shapes [N, B] throughout.
class EnsembleRMSprop(EnsembleAdam):
    """Table 8's torch.optim.RMSprop (its defaults: alpha 0.99, eps 1e-8); EnsembleAdam's methods reset and load it."""

    def __init__(self, params, lr, alpha=0.99, eps=1e-8):
        self.params, self.lr, self.alpha, self.eps = list(params), lr, alpha, eps
        for p in self.params:
            p.grad = torch.zeros_like(p)
        self.state = {p: dict(square_avg=torch.zeros_like(p)) for p in self.params}

    @torch.no_grad()
    def step(self):
        for p in self.params:
            square_avg = self.state[p]["square_avg"].mul_(self.alpha).addcmul_(p.grad, p.grad, value=1 - self.alpha)
            p.addcdiv_(p.grad, square_avg.sqrt().add_(self.eps), value=-self.lr)


def dqn_loss(ens, batch, gamma):
    obs, action, reward, next_obs, terminal = batch
    with torch.no_grad():
        next_q = ens.q_target(next_obs).max(dim=-1).values  # [N, B]
        # Bootstrap through time-limit truncation: only a terminal (or, on Atari, a lost life) stops the return.
        target = reward + gamma * (1 - terminal) * next_q
    q = ens.q(obs).gather(-1, action.view(1, -1, 1).expand(ens.num_members, -1, 1)).squeeze(-1)  # [N, B]
    # Huber loss, as SB3's DQN (the paper's codebase); the paper does not name its loss.
    return F.smooth_l1_loss(q, target, reduction="none").mean(dim=-1), q.detach().mean(dim=-1)


@torch.no_grad()
def clip_grad_norm_per_member(params, max_norm):
    """torch.nn.utils.clip_grad_norm_ applied to each member alone (members are separate agents), in place."""
    norm = torch.stack([p.grad.flatten(1).norm(dim=1) for p in params]).norm(dim=0)  # [N]: over all parameters
    scale = (max_norm / (norm + 1e-6)).clamp_(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *[1] * (p.dim() - 1)))


def dqn_update(ens, optimizer, batch, gamma, max_grad_norm):
    """One gradient step of every member. Returns detached per-member STATS [2, N] (no host sync)."""
    loss, q = dqn_loss(ens, batch, gamma)
    optimizer.zero_grad()
    loss.sum().backward()
    clip_grad_norm_per_member(optimizer.params, max_grad_norm)
    optimizer.step()
    return torch.stack([loss.detach(), q])


@torch.no_grad()
def evaluate(ens, env, episodes, epsilon, beta, num_resets, device, seed, global_step):
    """The composite agent at a small epsilon (Atari: whole games) on RNGs of its own: it never changes the training."""
    rng, returns = np.random.RandomState(episode_seed(seed, 1, global_step)), [0.0] * episodes
    generator = torch.Generator(device).manual_seed(episode_seed(seed, 1, global_step))
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 1, global_step, i))
        done = False
        while not done:
            action, _ = select_action(ens, obs, epsilon, beta, num_resets, env.action_space.n, device, rng, generator)
            obs, reward, terminated, truncated, _ = env.step(action)
            returns[i], done = returns[i] + float(reward), terminated or truncated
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
    depth, rr = NUM_LAYERS if args.reset_depth == "all" else args.reset_depth, args.replay_ratio
    # Alg. 1: initialise N agents (theta_1..theta_N) and the replay buffer D.
    ens = Ensemble(N, obs_shape, num_actions, args.hidden_size, cnn=atari).to(device)
    optimizer = {"adam": EnsembleAdam, "rmsprop": EnsembleRMSprop}[args.optimizer](ens.q.parameters(), args.lr)
    # A slot per step, and on Atari one per episode's last observation: 2 * total + 1 hold a whole run.
    rb = ReplayBuffer(min(args.buffer_size, (2 if atari else 1) * args.total_timesteps + 1),  # frame, dtype, stack:
                      *((obs_shape[1:], torch.uint8, obs_shape[0]) if atari else (obs_shape, torch.float32, 1)), device)
    # Everything the loop carries from step to step, in one place: a checkpoint saves it whole.
    loop = SimpleNamespace(global_step=0, grad_step=0, num_resets=0, episode=0, ep_return=0.0, ep_length=0,
                           stats_sum=torch.zeros(len(STATS), N, device=device), stats_count=0,
                           chosen_counts=torch.zeros(N, dtype=torch.long, device=device), checkpointed_at=0,
                           log_bytes={"progress": 0, "evals": 0, "resets": 0})
    if args.resume:  # before anything is written: a checkpoint that cannot be used leaves the folder as it was
        loop = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"), ens, optimizer, rb, loop)
    log = RunLog(args, device, loop, {
        "progress": ["global_step", "grad_step", "episodic_return", "episodic_length", "SPS", *STATS, "epsilon",
                     "oldest", *[f"p_select_{k}" for k in range(N)]],
        "evals": ["global_step", "return_mean", "return_std"], "resets": ["global_step", "grad_step", "member"]},
        STATS, f"{args.method} on {args.env} ({args.env_id}{', Atari-100k protocol' if atari else ''}), N={N}, "
        f"RR={args.replay_ratio}, reset depth {args.reset_depth}, device={device}")
    checkpoint = os.path.join(log.run_dir, "checkpoint.pt")
    try:
        reset_due(ens, optimizer, loop, args.reset_interval, rr, depth, log)  # a checkpoint comes before its resets
        obs, info = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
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
            next_obs, reward, terminated, truncated, next_info = env.step(action)
            r_learn, terminal = for_learning(reward, terminated, next_info.get("lives"), info.get("lives"), atari,
                                             args.reward_scale)
            rb.add(obs, action, r_learn, terminal, next_obs, terminated or truncated)
            obs, info, loop.ep_return, loop.ep_length = (next_obs, next_info, loop.ep_return + float(reward),
                                                         loop.ep_length + 1)
            # Alg. 1: for j = 1..RR, sample a minibatch and update theta_1..theta_N on it.
            while loop.grad_step < num_updates_due(t, args.learning_starts, rr):
                loop.stats_sum += dqn_update(ens, optimizer, rb.sample(args.batch_size), args.gamma, args.max_grad_norm)
                loop.stats_count, loop.grad_step = loop.stats_count + 1, loop.grad_step + 1
            # Target networks: every --target-update-interval env steps (SB3's period; Tables 7-8).
            if t > args.learning_starts and t % args.target_update_interval == 0:
                ens.update_targets(args.tau)
            if terminated or truncated:  # a whole game on Atari, never a lost life
                log.episode(loop, {"epsilon": round(epsilon, 6)})
                loop.episode += 1
                obs, info = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if t % args.eval_interval == 0 or t == args.total_timesteps:
                start = time.time()
                log.evaluation(loop, evaluate(ens, eval_env, args.eval_episodes, args.eval_epsilon, args.beta,
                                              loop.num_resets, device, args.seed, t), time.time() - start)
            # Checkpoints fall on episode ends (a resumed run goes on from there); a signal's stops the run.
            every = args.checkpoint_interval
            if (terminated or truncated) and (log.signal or every and t // every > loop.checkpointed_at // every):
                loop.checkpointed_at = t
                save_checkpoint(checkpoint, ens, optimizer, rb, loop)
                if log.signal and t < args.total_timesteps:
                    log.stop(loop)
            if t == args.total_timesteps:  # the final weights, for use elsewhere (the checkpoint holds the run)
                save_atomic(os.path.join(log.run_dir, "model.pt"), {"ensemble": ens.state_dict(), "config": vars(args)})
            reset_due(ens, optimizer, loop, args.reset_interval, rr, depth, log)
            log.bar.update(1)
    except KeyboardInterrupt:
        print(f"\ninterrupted; logs so far are in {log.run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        log.close()
    env.close()
    eval_env.close()
    return log.run_dir


# ---------------------------------------------------------------------------------------------
# The edges: arguments, environments, the run folder, logs and checkpoints.
def parse_args(argv=None):
    """The command line (--resume: the run's own), checked by each flag's type; then the task and its defaults."""
    p, argv = arguments(), sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.resume:
        return resumed(p, args, "rde_dqn", parse_args)
    args.argv, args.script, (args.env_id, args.family) = argv, "rde_dqn", resolve_env(args.env, p.error)
    defaults = {name: values[FAMILIES.index(args.family)] for name, values in PER_TASK.items()}
    if args.family == "atari":  # per game: Tables 6 and 7
        game = args.env_id[len("ALE/"):-len("-v5")]
        defaults.update(reset_interval=40_000 if game in RESET_INTERVAL_40K else 80_000,
                        reset_depth=2 if game in RESET_LAST_2 else 1)
    elif args.family == "minigrid" and ("FourRooms" in args.env_id or "SimpleCrossing" in args.env_id):
        defaults["reset_interval"] = 100_000  # Table 8: 1e5 for these, 2e5 for the other tasks
    vars(args).update({name: value for name, value in defaults.items() if getattr(args, name) is None})
    args.method = method_name("DQN", args.num_members, args.reset_interval)
    return args


# ------------------------------------------------------------------ the command line's pieces, the same in every script
class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit status 2 (argparse's)
        self.exit(2, f"{self.prog}: error: {message}\n")


def usage_error(message):  # bad input found after parsing (a run folder, a checkpoint): as argparse's
    Parser(prog=os.path.basename(__file__)).error(message)


def number(kind=float, low=-math.inf, high=math.inf, above=False):
    """argparse type of a finite number in [low, high] (above low with `above`), written as the paper's tables write
    it (1e6, 1_000_000) or as a fraction (a replay ratio of 1/3); a count (kind int) must be whole."""
    def parse(text):
        try:
            value = Fraction(text)
            if low <= value <= high and not (above and value == low) and (kind is float or value.denominator == 1):
                return kind(value)
        except (ValueError, ZeroDivisionError, OverflowError):
            pass
        bounds = [f" {'>' if above else '>='} {low}"] * (low > -math.inf) + [f" <= {high}"] * (high < math.inf)
        raise argparse.ArgumentTypeError(f"need a {'whole' if kind is int else 'finite'} number"
                                         f"{' and'.join(bounds)}, got '{text}'")
    return parse


def method_name(base, num_members, reset_interval):  # Sec. 4.1's X, SR+X, RDE+X as flags; Sec. 4.3's ablation
    if num_members == 1:
        return f"SR+{base}" if reset_interval > 0 else base
    return f"RDE+{base}" if reset_interval > 0 else f"RDE+{base} (no reset)"


def did_you_mean(name, candidates):
    close = difflib.get_close_matches(name, list(dict.fromkeys(candidates)), n=3, cutoff=0.75)
    return f" (did you mean {', '.join(close)}?)" if close else ""


# Atari-100k's 26 games and Table 8's MiniGrid tasks (App. B.3 lists SimpleCrossingS9N1 twice; the fifth is LavaGapS7).
ATARI_100K = ["Alien", "Amidar", "Assault", "Asterix", "BankHeist", "BattleZone", "Boxing", "Breakout",
              "ChopperCommand", "CrazyClimber", "DemonAttack", "Freeway", "Frostbite", "Gopher", "Hero", "Jamesbond",
              "Kangaroo", "Krull", "KungFuMaster", "MsPacman", "Pong", "PrivateEye", "Qbert", "RoadRunner", "Seaquest",
              "UpNDown"]
MINIGRID_TASKS = ["MiniGrid-GoToDoor-8x8-v0", "MiniGrid-LavaCrossingS9N1-v0", "MiniGrid-SimpleCrossingS9N1-v0",
                  "MiniGrid-FourRooms-v0", "MiniGrid-LavaGapS7-v0"]


def resolve_env(name, error):
    """(gymnasium id, family) of an Atari-100k game ('Ms Pacman') or ALE id (its variants differ only in what make_env
    sets: each is its game's ALE/<Game>-v5), a MiniGrid task ('FourRooms') or id, or a discrete-action gymnasium id."""
    __import__("ale_py"), __import__("minigrid")  # importing them registers the ALE/... and MiniGrid-... ids
    key = name.lower().replace(" ", "").replace("_", "")
    named = {g.lower(): (f"ALE/{g}-v5", "atari") for g in ATARI_100K}
    named.update({n.lower(): (t, "minigrid") for t in MINIGRID_TASKS for n in (t, t[9:-3])})  # t[9:-3]: FourRooms
    if key in named:
        return named[key]
    spec = gym.registry.get(name)
    if spec is None:
        known = [*ATARI_100K, *MINIGRID_TASKS, *(t[9:-3] for t in MINIGRID_TASKS), *gym.registry]
        error(f"unknown environment '{name}'{did_you_mean(name, known)}; an Atari-100k game (e.g. Pong) or any ALE id, "
              f"a MiniGrid task (e.g. FourRooms) or any MiniGrid id, or a discrete-action gymnasium id (CartPole-v1)")
    if spec.entry_point == "ale_py.env:AtariEnv":
        return next(i for i, s in gym.registry.items() if i.startswith("ALE/") and i.endswith("-v5")
                    and s.entry_point == spec.entry_point and s.kwargs["game"] == spec.kwargs["game"]), "atari"
    if name.startswith("MiniGrid-"):
        return name, "minigrid"
    try:  # error() exits by SystemExit, which `except Exception` lets through
        with gym.make(name) as probe:
            if not isinstance(probe.action_space, gym.spaces.Discrete):
                error(f"{name} has no discrete action space; DQN needs one")
            if not (isinstance(probe.observation_space, gym.spaces.Box) and len(probe.observation_space.shape) == 1):
                error(f"{name} has no flat Box observation; use an Atari, MiniGrid or vector-observation task")
    except Exception as e:  # e.g. an optional dependency of that environment is missing
        error(f"cannot make {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    return name, "classic"


# MiniGrid as one vector: the image cells' (object, colour, state) indices over their largest in minigrid.core.constants
# ('agent' 10, 'grey' 5, 'locked' 2), the direction one-hot and the mission's words (GoToDoor's target colour).
IMAGE_SCALE = np.array([10.0, 5.0, 2.0], dtype=np.float32)
MISSION_WORDS = ["red", "green", "blue", "purple", "yellow", "grey", "door", "key", "ball", "box", "goal", "lava",
                 "wall", "go", "pick", "open", "put", "next", "get", "avoid", "find", "reach", "unlock", "opening"]


def minigrid_vector(obs):
    return np.concatenate([(obs["image"] / IMAGE_SCALE).ravel(), np.eye(4)[obs["direction"]],
                           np.isin(MISSION_WORDS, obs["mission"].split())]).astype(np.float32)


def make_env(env_id, family):
    __import__("ale_py"), __import__("minigrid")  # importing them registers the ALE/... and MiniGrid-... ids
    if family == "atari":  # the Atari-100k protocol (Table 7): no sticky actions, 30 no-ops, 108k-frame cap
        env = gym.make(env_id, frameskip=1, repeat_action_probability=0.0, full_action_space=False,
                       max_num_frames_per_episode=108_000)
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True,
                                              terminal_on_life_loss=False)  # life loss: for learning only, in main
        return gym.wrappers.FrameStackObservation(env, 4)  # padding: the reset frame, as ReplayBuffer rebuilds it
    if family == "minigrid":
        space = gym.spaces.Box(0.0, 1.0, (7 * 7 * 3 + 4 + len(MISSION_WORDS),), np.float32)
        return gym.wrappers.TransformObservation(gym.make(env_id, max_steps=100), minigrid_vector, space)  # Table 8
    return gym.make(env_id)  # classic control: flat observations as they are


def for_learning(reward, terminated, lives, prev_lives, atari, reward_scale):
    """Reward and terminal as learned: Atari's clipped to [-1, 1], a terminal per lost life (Table 7); else scaled."""
    if not atari:
        return float(reward) * reward_scale, bool(terminated)
    return float(np.clip(reward, -1.0, 1.0)), bool(terminated or (lives is not None and lives < prev_lives))


def episode_seed(*keys):
    """The seed of one episode from (run seed, 0 train / 1 evaluation, index...): a resumed run meets the same ones."""
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


def save_checkpoint(path, ens, optimizer, rb, loop):
    """The whole run state, written to a temporary file and renamed: the previous one stays whole until this one is."""
    state = {"script": "rde_dqn", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizer": optimizer.state_dict(), "loop": vars(loop),
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # copies of the filled slots: a slice would be saved with the whole capacity behind it
             "buffer": {**{name: getattr(rb, name)[:rb.size].to("cpu", copy=True) for name in rb.TENSORS},
                        "pos": rb.pos, "new_episode": rb.new_episode, "newest": rb.newest}}
    save_atomic(path, state)


def load_checkpoint(path, ens, optimizer, rb, fresh):
    """A checkpoint restored into freshly built objects; returns the loop state. One line if it cannot be used."""
    state = read_checkpoint(path, "rde_dqn", ens.num_members)
    if set(state.get("loop") or {}) != set(vars(fresh)):  # the loop state `fresh` is what this version's main carries
        usage_error(f"{path} was written by another version of rde_dqn.py (its loop state differs); use that version")
    try:
        ens.load_state_dict(state["ensemble"])
        optimizer.load_state_dict(state["optimizer"])
        buffer = state["buffer"]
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


# ----------------------------------------------------------------------------- the same in every script
def resumed(p, args, script, parse_args):  # --resume: config.json's argv parsed again (today's --cuda, --progress-bar)
    defaults, fail = vars(p.parse_args([])), lambda why: p.error(f"--resume {args.resume}: {why}")
    today = [k for k, v in vars(args).items() if v != defaults[k] and k not in ("resume", "cuda", "progress_bar")]
    if today:
        fail(f"a run goes on with its own settings: leave out --{', --'.join(today).replace('_', '-')}")
    try:
        config = json.loads(open(os.path.join(args.resume, "config.json")).read())
    except (OSError, ValueError) as e:
        fail(f"cannot read its config.json ({type(e).__name__})")
    argv = config.get("argv") if isinstance(config, dict) and config.get("script") == script else None
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        fail(f"its config.json holds no {script}.py command line (a run of another script or of an older version)")
    run = vars(parse_args(argv))
    changed = [f"{k} {run.get(k, 'unknown')!r} (config.json: {config.get(k, 'unknown')!r})" for k in
               sorted({*config, *run} - {"device", "cuda", "progress_bar"}) if run.get(k, "?") != config.get(k, "?")]
    if changed:
        fail(f"its command line now gives {', '.join(changed)}; resume it with the {script}.py that started it")
    return argparse.Namespace(**{**run, "resume": args.resume, "cuda": args.cuda, "progress_bar": args.progress_bar})


def read_checkpoint(path, script, num_members):  # a checkpoint of this script and ensemble size, or one line
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)  # our own file; RNG states stay on CPU
    except Exception as e:  # missing (one is written every --checkpoint-interval steps), cut short or corrupt
        usage_error(f"cannot read {path} ({'missing' if isinstance(e, FileNotFoundError) else 'truncated or corrupt'})")
    if not isinstance(state, dict) or state.get("script") != script or state["num_members"] != num_members:
        usage_error(f"{path} was not written by {script}.py with --num-members {num_members}")
    return state


def save_atomic(path, state):  # torch.save, renamed once whole: the file before stays whole; a full disk: one line
    try:
        with open(path + ".tmp", "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(path + ".tmp", path)
    except OSError as e:
        os.path.exists(path + ".tmp") and os.remove(path + ".tmp")
        usage_error(f"cannot write {path} ({e.strerror or e}); the one before it, if any, is whole")


def claim_run_dir(args, device):  # the run folder, locked till the process ends; another run's logs in it: refused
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
    if not os.access(run_dir, os.W_OK | os.X_OK):  # before anything is written into it
        usage_error(f"cannot use {run_dir} as a run folder (it is read-only)")
    found = [] if args.resume else sorted(set(os.listdir(run_dir)) & {"config.json", "progress.csv", "evals.csv",
                                                                       "resets.csv", "checkpoint.pt", "model.pt"})
    if found:
        usage_error(f"{run_dir} holds another run's logs ({', '.join(found)}): another --log-dir, or --resume it")
    if not args.resume:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump({**vars(args), "device": str(device)}, f, indent=2)
    return run_dir, lock


class RunLog:
    """The CSVs (a row flushed as written; on --resume cut to the checkpoint's bytes), the bar, the signals."""

    def __init__(self, args, device, loop, fields, stats, title):
        self.stats, (self.run_dir, self.lock) = stats, claim_run_dir(args, device)
        paths = {name: os.path.join(self.run_dir, name + ".csv") for name in fields}
        for name, path in paths.items() if args.resume else []:  # every log is checked before any is cut
            if not os.path.isfile(path) or os.path.getsize(path) < loop.log_bytes[name]:
                usage_error(f"{path} is shorter than its checkpoint counts: it was cut or replaced; start again")
        if args.resume and (open(paths["evals"]).read().split() or [""])[-1].startswith(f"{args.total_timesteps},"):
            usage_error(f"--resume {args.resume}: the run is complete, at step {args.total_timesteps}; nothing changed")
        self.files = {name: open(path, "a" if args.resume else "w", newline="") for name, path in paths.items()}
        self.writers = {name: csv.DictWriter(f, fields[name], lineterminator="\n") for name, f in self.files.items()}
        for name, f in self.files.items():  # on --resume the rows written after the checkpoint go
            f.truncate(loop.log_bytes[name]) if args.resume else self.write(loop, name, None)
        print(f"{title}; {'resuming at step %d in' % loop.global_step if args.resume else 'logging to'} {self.run_dir}",
              file=sys.stderr, flush=True)  # on its own line, before the bar
        self.bar = tqdm(total=args.total_timesteps, initial=loop.global_step, disable=not args.progress_bar,
                        unit="step", mininterval=1.0)
        omp = os.environ.get("OMP_NUM_THREADS", "")
        fixed = args.threads or (int(omp) if omp.isdigit() else 0)  # else the count adapts: fit_threads
        torch.set_num_threads(fixed or torch.get_num_threads())
        self.seen = None if fixed or not os.path.exists("/proc/stat") else fit_threads()
        self.last_row = [time.time(), loop.global_step]  # SPS since then; an evaluation moves the time on
        self.signal, self.prior = None, {s: signal.signal(s, self.on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def on_signal(self, signum, frame):  # SIGTERM or Ctrl-C: checkpoint at the episode's end, stop; Ctrl-C twice: now
        if self.signal and signum == signal.SIGINT:  # (a SIGTERM may come twice: the job's shell passes Slurm's on)
            raise KeyboardInterrupt
        self.signal = self.signal or signum

    def write(self, loop, name, row, line=None):
        """A row of log `name` (None: its header), flushed, and `line` printed above the bar."""
        self.writers[name].writerow(row) if row else self.writers[name].writeheader()
        self.files[name].flush()
        loop.log_bytes[name] = self.files[name].tell()
        if line:
            self.bar.write(f"step {loop.global_step}: {line}")

    def episode(self, loop, extra):
        """progress.csv's row of the episode that ended: return, mean update stats, members chosen, SPS; sums reset."""
        counts, (start, step), now = loop.chosen_counts.tolist(), self.last_row, time.time()
        row = {"global_step": loop.global_step, "grad_step": loop.grad_step, "episodic_return": loop.ep_return,
               "episodic_length": loop.ep_length, "SPS": round((loop.global_step - step) / max(now - start, 1e-9), 1),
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
        self.last_row, self.seen = [now, loop.global_step], self.seen and fit_threads(self.seen)
        loop.stats_sum.zero_()
        loop.chosen_counts.zero_()
        loop.stats_count, loop.ep_return, loop.ep_length = 0, 0.0, 0

    def evaluation(self, loop, row, seconds):
        self.last_row[0] += seconds  # SPS counts training time only
        self.write(loop, "evals", {"global_step": loop.global_step, **row},
                   "eval " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()))

    def stop(self, loop, what=None):  # one line: `what` is not finite (exit 1), or a signal's checkpoint is written
        self.bar.close()
        print(f"step {loop.global_step}: {what} is not finite: the training diverged (a smaller --lr?); its logs and "
              f"its last checkpoint are kept in {self.run_dir}" if what else f"step {loop.global_step}: stopped by "
              f"{signal.Signals(self.signal).name}, checkpointed at the episode's end: --resume {self.run_dir} goes on",
              file=sys.stderr)
        sys.exit(1 if what else 128 + self.signal)  # a signal's: 128 + its number, as a shell reports it

    def close(self):
        for s, handler in self.prior.items():
            signal.signal(s, handler)
        os.close(self.lock)
        for f in [self.bar, *self.files.values()]:
            f.close()


def check_memory(nbytes, device, meminfo="/proc/meminfo"):  # a buffer more than the memory free: refused, one line
    lines = open(meminfo).readlines() if os.path.exists(meminfo) else []  # none where not Linux: not checked
    free = next((int(line.split()[1]) * 1024 for line in lines if line.startswith("MemAvailable:")), math.inf)
    free = torch.cuda.mem_get_info(device)[0] if torch.device(device).type == "cuda" else free
    if nbytes > free:
        usage_error(f"the replay buffer needs {nbytes / 2**30:.1f} GiB, more than the {free / 2**30:.1f} GiB free")


CORES = torch.get_num_threads()  # torch's own count, one per core, read at import: the most a run takes


def fit_threads(seen=None):
    """torch's threads: the cores other processes left free since the look `seen` (/proc/stat; docs/speed.md)."""
    ticks = [int(v) for v in open("/proc/stat").readline().split()[1:]]  # all cores: user nice system idle iowait ...
    now, hz = (sum(ticks), ticks[3] + ticks[4], sum(os.times()[:2])), os.sysconf("SC_CLK_TCK")
    total, idle, own = (a - b for a, b in zip(now, seen or now))
    wall = total / hz / (os.cpu_count() or 1)  # seconds since the last look
    if seen and wall < 0.1:  # a few clock ticks tell nothing: the next look is longer
        return seen
    others = ((total - idle) / hz - own) / wall if seen else CORES  # cores that other processes keep busy
    torch.set_num_threads(max(1, min(CORES, CORES - math.ceil(others - 0.25))))
    return now


if __name__ == "__main__":
    main()
