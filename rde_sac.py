"""RDE+SAC: Reset with Deep Ensemble agents on top of SAC, for the DeepMind Control Suite.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep Ensemble Agents",
NeurIPS 2023. N SAC agents share one replay buffer, are reset one at a time (Sec. 3.1) and are composed into the
single agent that acts by a softmax over the action values of the member reset longest ago (Sec. 3.2, Eq. 2).
Algorithm 1 is the training loop in `main`. The RDE section (selection_probs, draw_member, num_updates_due,
num_resets_due, members_due, oldest_member) lifts out whole into a single-agent codebase: docs/porting.md.

    python rde_sac.py --env humanoid-run --replay-ratio 4                      # RDE+SAC (N=2)
    python rde_sac.py --env humanoid-run --replay-ratio 4 --num-members 1      # SR+SAC
    python rde_sac.py --env humanoid-run --num-members 1 --reset-interval 0    # SAC
"""
import argparse
import csv
import difflib
import fcntl
import json
import logging
import math
import os
import random
import signal
import sys
import time
from fractions import Fraction
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
from torch.optim.adam import adam  # torch.optim.Adam's functional form
from tqdm import tqdm

os.environ.setdefault("MUJOCO_GL", "disable")  # nothing is rendered; avoids GLFW's display warning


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


def arguments():
    """Every flag with its default (Table 4's unless the help says otherwise) and, in its type, the values it takes."""
    p = Parser(prog="rde_sac.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    on_off, count, positive = argparse.BooleanOptionalAction, number(int, 0), number(float, 0, above=True)
    g = p.add_argument_group("experiment").add_argument
    g("--env", "--env-id", dest="env", default="humanoid-run", help="DMC task (Table 5) or gymnasium id")
    g("--exp-name", default="rde_sac", help="name used in the default run folder")
    g("--seed", type=number(int, 0, 2**32 - 1), default=1, help="seed of python, numpy, torch and the environment")
    g("--cuda", action=on_off, default=True, help="use CUDA if available")
    g("--total-timesteps", type=number(int, 1), default=1_000_000, help="environment steps")
    g = p.add_argument_group("SAC (defaults: Table 4)").add_argument
    g("--learning-starts", type=count, default=5000, help="initial steps of uniform random actions")
    g("--batch-size", type=number(int, 1), default=1024, help="minibatch size")
    g("--buffer-size", type=number(int, 1), default=1_000_000, help="replay buffer capacity")
    g("--gamma", type=number(float, 0, 1), default=0.99, help="discount factor")
    g("--tau", type=number(float, 0, 1, above=True), default=0.005, help="target smoothing, every gradient step")
    g("--lr", type=positive, default=None, help="Adam learning rate; None: 1e-4 for humanoid-run, else 3e-4")
    g("--hidden-size", type=number(int, 1), default=1024, help="units of each of the 2 hidden layers")
    g("--alpha-init", type=positive, default=1.0, help="initial entropy temperature")
    g = p.add_argument_group("RDE (defaults: Table 4)").add_argument
    g("--num-members", type=number(int, 1), default=2, help="ensemble size N (1 = SAC or SR+SAC)")
    g("--replay-ratio", type=positive, default=1.0, help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g("--reset-interval", type=count, default=400_000, help="T_reset, gradient steps of one member; 0 = never")
    g("--beta", type=number(), default=50.0, help="action-select coefficient of Eq. 2")
    g("--prime-updates", type=count, default=0, help="not the paper's: a burst of extra gradient steps on the first "
      "transitions when learning starts (Nikishin et al. 2022, Sec. 3), uncounted by the schedule; 0 = none")
    g = p.add_argument_group("evaluation, logging and checkpoints (ours: the paper does not give them)").add_argument
    g("--eval-interval", type=number(int, 1), default=10_000, help="environment steps between evaluations")
    g("--eval-episodes", type=number(int, 1), default=5, help="episodes per evaluation")
    g("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g("--progress-bar", action=on_off, default=True, help="show a progress bar")
    g("--threads", type=count, default=0, help="torch's CPU threads; 0: the cores other processes leave free")
    g("--checkpoint-interval", type=count, default=100_000, help="env steps between checkpoints (at episode ends)")
    g("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR, with the flags it was started with")
    return p


# ---------------------------------------------------------------------------------------------
# Networks, batched over the ensemble: weights [N, (2,) in, out], one product per layer for all
# members. Every member's parameters are drawn by `init_member`, so a reset re-draws one slice.
class EnsembleLinear(nn.Module):
    """A linear layer per member: y[k] = x[k] @ W[k] + b[k]; x may omit the member dims."""

    def __init__(self, ens_shape, in_features, out_features):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(*ens_shape, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(*ens_shape, 1, out_features))

    def init_member(self, k):
        bound = 1 / math.sqrt(self.weight.shape[-2])  # nn.Linear's default initialisation
        self.weight[k].uniform_(-bound, bound)  # in place: the optimizer keeps holding this tensor
        self.bias[k].uniform_(-bound, bound)

    def forward(self, x, member=None):
        w, b = (self.weight, self.bias) if member is None else (self.weight[member], self.bias[member])
        return x @ w + b


def mlp(ens_shape, sizes):
    return nn.ModuleList(EnsembleLinear(ens_shape, i, o) for i, o in zip(sizes[:-1], sizes[1:]))


def forward_mlp(layers, x, member=None):
    *hidden, output = layers  # a list (slicing a ModuleList builds a new one, each call)
    for layer in hidden:
        x = layer(x, member).relu_()  # in place: the layer's output is not kept for its backward
    return output(x, member)


class Ensemble(nn.Module):
    """N SAC agents: tanh-Gaussian actors, twin critics with targets, entropy temperatures."""

    def __init__(self, num_members, obs_dim, act_dim, hidden, action_low, action_high, alpha_init):
        super().__init__()
        self.num_members, self.alpha_init = num_members, alpha_init
        self.actor = mlp((num_members,), [obs_dim, hidden, hidden, 2 * act_dim])  # mean and log-std
        self.critic = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])  # twins: dim 1
        self.critic_target = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.empty(num_members))
        self.register_buffer("action_scale", torch.as_tensor((action_high - action_low) / 2, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((action_high + action_low) / 2, dtype=torch.float32))
        for k in range(num_members):
            self.init_member(k)

    @torch.no_grad()
    def init_member(self, k):
        """Draw member k afresh: actor, both critics, targets copied from the critics, temperature."""
        for layer in [*self.actor, *self.critic]:
            layer.init_member(k)
        for target, source in zip(self.critic_target.parameters(), self.critic.parameters()):
            target[k] = source[k]
        self.log_alpha[k] = math.log(self.alpha_init)

    def act(self, obs, generator=None):
        """obs [B, obs] -> sampled actions [N, B, A], their log-probs [N, B], mean actions [N, B, A]."""
        mean, log_std = forward_mlp(self.actor, obs).chunk(2, dim=-1)
        log_std = -5 + 0.5 * (2 - -5) * (torch.tanh(log_std) + 1)  # squashed into [-5, 2], as CleanRL's SAC
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        x = mean + log_std.exp() * noise
        y = torch.tanh(x)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)).sum(-1)  # tanh change of variables
        scale, bias = self.action_scale, self.action_bias
        return y * scale + bias, log_prob, torch.tanh(mean) * scale + bias

    def q(self, obs, action, target=False, member=None):
        """Twin Q-values [N, 2, B] of obs [B, obs] and actions [B, A] or [N, B, A]; `member`: its alone, [2, B]."""
        x = torch.cat([obs.expand(*action.shape[:-1], obs.shape[-1]), action], dim=-1)
        if x.dim() == 3:
            x = x.unsqueeze(1)  # [N, 1, B, in]: both twins see the member's own actions
        return forward_mlp(self.critic_target if target else self.critic, x, member).squeeze(-1)

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in zip(self.critic_target.parameters(), self.critic.parameters()):
            target.lerp_(source, tau)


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


def make_optimizers(ens, lr):
    return {"actor": EnsembleAdam(ens.actor.parameters(), lr), "critic": EnsembleAdam(ens.critic.parameters(), lr),
            "alpha": EnsembleAdam([ens.log_alpha], lr)}


# ---------------------------------------------------------------------------------------------
# Replay buffer: a row per transition (obs, action, reward, next_obs, terminated), on the training device.
class ReplayBuffer:
    def __init__(self, capacity, obs_dim, act_dim, device):
        self.split = [obs_dim, act_dim, 1, obs_dim, 1]
        check_memory(capacity * sum(self.split) * 4, device)  # float32 rows, before they are allocated
        self.data = torch.zeros(capacity, sum(self.split), device=device)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs, action, reward, next_obs, terminated):
        row = np.concatenate([obs, action, [reward], next_obs, [float(terminated)]]).astype(np.float32)
        self.data[self.pos] = torch.from_numpy(row)
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, batch_size):
        idx = torch.randint(0, self.size, (batch_size,), device=self.data.device)
        obs, action, reward, next_obs, terminated = self.data[idx].split(self.split, dim=-1)
        return obs, action, reward.squeeze(-1), next_obs, terminated.squeeze(-1)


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
def reset_member(ens, optimizers, k):
    """Alg. 1, 'Reset theta_k': member k as freshly built (networks, targets, temperature, Adam's state); no other."""
    ens.init_member(k)
    for opt in optimizers.values():
        opt.reset_member(k)


def reset_due(ens, optimizers, loop, reset_interval, replay_ratio, log):
    """Every reset due by env step loop.global_step (members_due), each logged."""
    for k in members_due(loop.global_step, loop.num_resets, reset_interval, ens.num_members, replay_ratio):
        reset_member(ens, optimizers, k)
        loop.num_resets += 1
        log.write(loop, "resets", {"global_step": loop.global_step, "grad_step": loop.grad_step, "member": k},
                  f"reset member {k}")


@torch.no_grad()
def composite_action(ens, obs, beta, num_resets, deterministic=False, generator=None):
    """Alg. 1: every member proposes a_t^i; the oldest member's critic scores each proposal (min of its twins); one is
    drawn with p_select (Eq. 2), uniform before the first reset. Returns action [A] and member [1] on the device."""
    sampled, _, mean = ens.act(obs.unsqueeze(0), generator)
    proposals = (mean if deterministic else sampled).squeeze(1)  # [N, A]
    if ens.num_members == 1:  # p_select = [1]: the one proposal is the action, nothing to draw
        return proposals[0], torch.zeros(1, dtype=torch.long, device=obs.device)
    q = ens.q(obs, proposals, member=oldest_member(num_resets, ens.num_members)).min(dim=0).values
    _, chosen = draw_member(selection_probs(q, beta), num_resets, generator)
    return proposals[chosen].squeeze(0), chosen


# ---------------------------------------------------------------------------------------------
# SAC's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N').
# Every loss is [N] (one per member); shapes are [N, B] throughout, never [B, B].
def critic_loss(ens, batch, gamma):
    obs, action, reward, next_obs, terminated = batch
    with torch.no_grad():
        next_action, next_log_prob, _ = ens.act(next_obs)
        next_q = ens.q(next_obs, next_action, target=True).min(dim=1).values  # [N, B]
        alpha = ens.log_alpha.exp().unsqueeze(-1)
        # Bootstrap through time-limit truncation: only true termination stops the return.
        target = reward + gamma * (1 - terminated) * (next_q - alpha * next_log_prob)
    q = ens.q(obs, action)  # [N, 2, B]
    return (q - target.unsqueeze(1)).pow(2).mean(dim=-1).sum(dim=-1), q.mean(dim=(1, 2))  # twin losses summed


def actor_alpha_loss(ens, obs, target_entropy):
    action, log_prob, _ = ens.act(obs)
    ens.critic.requires_grad_(False)  # the actor loss trains the actor only
    q = ens.q(obs, action).min(dim=1).values  # [N, B]
    ens.critic.requires_grad_(True)
    alpha = ens.log_alpha.exp().detach().unsqueeze(-1)
    actor_loss = (alpha * log_prob - q).mean(dim=-1)
    alpha_loss = -(ens.log_alpha.unsqueeze(-1) * (log_prob.detach() + target_entropy)).mean(dim=-1)
    return actor_loss, alpha_loss


STATS = ["qf_loss", "qf_value", "actor_loss", "alpha_loss"]  # sac_update's, per member, in progress.csv


def sac_update(ens, optimizers, batch, gamma, tau, target_entropy):
    """One gradient step of every member. Returns detached per-member STATS [4, N] (no host sync)."""
    qf_loss, qf_value = critic_loss(ens, batch, gamma)
    optimizers["critic"].zero_grad()
    qf_loss.sum().backward()
    optimizers["critic"].step()
    actor_loss, alpha_loss = actor_alpha_loss(ens, batch[0], target_entropy)
    optimizers["actor"].zero_grad()
    optimizers["alpha"].zero_grad()
    (actor_loss.sum() + alpha_loss.sum()).backward()
    optimizers["actor"].step()
    optimizers["alpha"].step()
    ens.update_targets(tau)  # target update period 1 (Table 4)
    return torch.stack([qf_loss, qf_value, actor_loss, alpha_loss]).detach()


@torch.no_grad()
def evaluate(ens, env, episodes, beta, num_resets, device, seed, global_step):
    """The composite agent with mean actions, chosen with p_select as in training; its draws come from a generator of
    its own, seeded by (seed, step), so that evaluating never changes the training run. Returns the evaluation row."""
    generator = torch.Generator(device).manual_seed(episode_seed(seed, 1, global_step))
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 1, global_step, i))
        done, ret = False, 0.0
        while not done:
            action, _ = composite_action(ens, torch.as_tensor(obs, dtype=torch.float32, device=device), beta,
                                         num_resets, deterministic=True, generator=generator)
            obs, reward, terminated, truncated, _ = env.step(action.cpu().numpy())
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
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    env, eval_env = make_env(args.env_id), make_env(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N, rr = args.num_members, args.replay_ratio
    # Alg. 1: initialise N agents (theta_1..theta_N) and the replay buffer D.
    ens = Ensemble(N, obs_dim, act_dim, args.hidden_size, env.action_space.low, env.action_space.high,
                   args.alpha_init).to(device)
    optimizers = make_optimizers(ens, args.lr)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    target_entropy = -float(act_dim)  # SB3's (and the SAC paper's) -dim(A)
    # Everything the loop carries from step to step, in one place: a checkpoint saves it whole.
    loop = SimpleNamespace(global_step=0, grad_step=0, num_resets=0, episode=0, ep_return=0.0, ep_length=0,
                           stats_sum=torch.zeros(len(STATS), N, device=device), stats_count=0,
                           chosen_counts=torch.zeros(N, dtype=torch.long, device=device), checkpointed_at=0,
                           log_bytes={"progress": 0, "evals": 0, "resets": 0})
    if args.resume:  # before anything is written: a checkpoint that cannot be used leaves the folder as it was
        loop = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"), ens, optimizers, rb, loop)
    log = RunLog(args, device, loop, {
        "progress": ["global_step", "grad_step", "episodic_return", "episodic_length", "SPS", *STATS, "oldest",
                     *[f"alpha_{k}" for k in range(N)], *[f"p_select_{k}" for k in range(N)]],
        "evals": ["global_step", "return_mean", "return_std"], "resets": ["global_step", "grad_step", "member"]},
        STATS, f"{args.method} on {args.env} ({args.env_id}), N={N}, RR={args.replay_ratio}, device={device}")
    checkpoint, model = os.path.join(log.run_dir, "checkpoint.pt"), os.path.join(log.run_dir, "model.pt")
    try:
        reset_due(ens, optimizers, loop, args.reset_interval, rr, log)  # a checkpoint comes before its step's resets
        obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
        while loop.global_step < args.total_timesteps:
            t = loop.global_step = loop.global_step + 1
            # Alg. 1: a_t^i ~ pi_i(.|s_t) for every member; sample a_t with p_select (Eq. 2).
            if t <= args.learning_starts:
                action = np.random.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            else:
                action, chosen = composite_action(ens, torch.as_tensor(obs, dtype=torch.float32, device=device),
                                                  args.beta, loop.num_resets)
                action = action.cpu().numpy()  # the step's one host sync
                loop.chosen_counts[chosen] += 1
                if not np.isfinite(action).all():
                    log.stop(loop, f"the action of member {int(chosen)}")
            # Alg. 1: execute a_t, store the transition in D.
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rb.add(obs, action, reward, next_obs, terminated)
            obs, loop.ep_return, loop.ep_length = next_obs, loop.ep_return + float(reward), loop.ep_length + 1
            for _ in range(args.prime_updates if t == args.learning_starts + 1 else 0):  # --prime-updates, uncounted
                sac_update(ens, optimizers, rb.sample(args.batch_size), args.gamma, args.tau, target_entropy)
            # Alg. 1: for j = 1..RR, sample a minibatch and update theta_1..theta_N on it.
            while loop.grad_step < num_updates_due(t, args.learning_starts, rr):
                loop.stats_sum += sac_update(ens, optimizers, rb.sample(args.batch_size), args.gamma, args.tau,
                                             target_entropy)
                loop.stats_count, loop.grad_step = loop.stats_count + 1, loop.grad_step + 1
            if terminated or truncated:
                log.episode(loop, {f"alpha_{k}": a for k, a in enumerate(ens.log_alpha.detach().exp().tolist())})
                loop.episode += 1
                obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if t % args.eval_interval == 0 or t == args.total_timesteps:
                start = time.time()
                log.evaluation(loop, evaluate(ens, eval_env, args.eval_episodes, args.beta, loop.num_resets, device,
                                              args.seed, t), time.time() - start)
            # Checkpoints fall on episode ends (a resumed run goes on from there); a signal's stops the run.
            every = args.checkpoint_interval
            if (terminated or truncated) and (log.signal or every and t // every > loop.checkpointed_at // every):
                loop.checkpointed_at = t
                save_checkpoint(checkpoint, ens, optimizers, rb, loop)
                if log.signal and t < args.total_timesteps:
                    log.stop(loop)
            if t == args.total_timesteps:  # the final weights, for use elsewhere (the checkpoint holds the run)
                save_atomic(model, {"ensemble": ens.state_dict(), "config": vars(args)})
            reset_due(ens, optimizers, loop, args.reset_interval, rr, log)
            log.bar.update(1)
    except KeyboardInterrupt:
        print(f"\ninterrupted; logs so far are in {log.run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        for closing in (log, env, eval_env):
            closing.close()
    return log.run_dir


# ---------------------------------------------------------------------------------------------
# The edges: arguments, environments, the run folder, logs and checkpoints.
def parse_args(argv=None):
    """The command line (--resume: the run's own, see `resumed`), checked flag by flag in `arguments`; then the task."""
    p, argv = arguments(), sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.resume:
        return resumed(p, args, "rde_sac", parse_args)
    args.argv, args.script, args.env_id = argv, "rde_sac", resolve_env_id(args.env, p.error)
    if args.lr is None:
        args.lr = 1e-4 if args.env_id == "dm_control/humanoid-run-v0" else 3e-4  # Table 4, on the resolved task
    args.method = method_name("SAC", args.num_members, args.reset_interval)
    return args


def resolve_env_id(name, error):
    """The gymnasium id of a DMC task named as the paper does ('cheetah-run') or of a continuous gymnasium task."""
    import gymnasium as gym
    import shimmy  # noqa: F401  (registers dm_control/<domain>-<task>-v0)
    dmc = [i[len("dm_control/"):-len("-v0")] for i in gym.registry if i.startswith("dm_control/")]
    env_id = f"dm_control/{name}-v0" if name in dmc else name
    if env_id not in gym.registry:
        error(f"unknown environment '{name}'{did_you_mean(name, [*dmc, *gym.registry])}; a DMC domain-task (Table 5: "
              f"cheetah-run, finger-turn_hard, ...) or a gymnasium id with continuous actions, e.g. Pendulum-v1")
    try:
        with make_env(env_id) as probe:
            continuous = isinstance(probe.action_space, gym.spaces.Box)
    except Exception as e:  # e.g. an optional dependency of that environment is missing
        error(f"cannot make {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    if not continuous:
        error(f"{name} has no continuous action space; SAC needs one")
    return env_id


def make_env(env_id):
    import gymnasium as gym
    import shimmy  # noqa: F401  (registers dm_control/<domain>-<task>-v0)
    logging.getLogger("absl").setLevel(logging.ERROR)  # MuJoCo's model-compiler deprecation notices
    return gym.wrappers.FlattenObservation(gym.make(env_id))  # DMC observations are dicts


def episode_seed(*keys):  # from (run seed, 0 training / 1 evaluation, index...): a resumed run meets the same episodes
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


def save_checkpoint(path, ens, optimizers, rb, loop):
    """The whole run state, written to a temporary file and renamed: the previous one stays whole until this is."""
    state = {"script": "rde_sac", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()}, "loop": vars(loop),
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # a copy of the filled rows: a slice would be saved with the whole capacity behind it
             "buffer": {"data": rb.data[:rb.size].to("cpu", copy=True), "pos": rb.pos}}
    save_atomic(path, state)


def load_checkpoint(path, ens, optimizers, rb, fresh):
    """Restore a checkpoint into freshly built objects; returns the loop state, or exits with one line."""
    state = read_checkpoint(path, "rde_sac", ens.num_members)
    if set(state.get("loop") or {}) != set(vars(fresh)):  # the loop state `fresh` is what this version's main carries
        usage_error(f"{path} was written by another version of rde_sac.py (its loop state differs); resume with that")
    try:
        ens.load_state_dict(state["ensemble"])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        n = len(state["buffer"]["data"])
        rb.data[:n], rb.size, rb.pos = state["buffer"]["data"], n, state["buffer"]["pos"]
    except (RuntimeError, KeyError, ValueError) as e:
        usage_error(f"{path} does not fit the run's config ({str(e).splitlines()[0]})")
    random.setstate(state["rng"]["python"])
    np.random.set_state(state["rng"]["numpy"])
    torch.set_rng_state(state["rng"]["torch"])
    if state["rng"]["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    loop, device = state["loop"], fresh.stats_sum.device
    return SimpleNamespace(**{k: v.to(device) if torch.is_tensor(v) else v for k, v in loop.items()})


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
