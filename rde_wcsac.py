"""RDE+WCSAC: Reset with Deep Ensemble agents on top of Worst-Case SAC, for safe RL.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep
Ensemble Agents", NeurIPS 2023, Sec. 5. N WCSAC agents (Yang et al., AAAI 2021: SAC plus a Gaussian
safety critic whose CVaR, Eq. 1, is kept under a cost limit by a Lagrange multiplier) share one replay
buffer, are reset one at a time (Sec. 3.1) and are composed into the single agent that acts by
p_safe = kappa * p_select + (1 - kappa) * p_select^c (Eq. 2 on the oldest member's reward Q, Eq. 3 on
its CVaR). Algorithm 1 is the training loop in `main`. The paper's tasks (Safety Gym's PointGoal1,
PointButton1, CarGoal1) need Safety-Gymnasium, in its own Python 3.10 environment (bash setup_safety.sh).

    python rde_wcsac.py --env SafetyPointGoal1-v0                                      # RDE+WCSAC (N=2)
    python rde_wcsac.py --env SafetyPointGoal1-v0 --num-members 1                      # SR+WCSAC
    python rde_wcsac.py --env SafetyPointGoal1-v0 --num-members 1 --reset-interval 0   # WCSAC
"""
import argparse
import contextlib
import csv
import ctypes
import difflib
import fcntl
import io
import json
import math
import os
import random
import re
import sys
import time
from fractions import Fraction
from types import SimpleNamespace

with contextlib.redirect_stderr(io.StringIO()):  # on the safety stack gymnasium loads gymnasium-robotics,
    import gymnasium as gym                      # which prints a notice about Adroit tasks at import
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

os.environ.setdefault("MUJOCO_GL", "disable")  # nothing is rendered; avoids GLFW's display warning


def arguments():
    """Every flag with its default, Table 9's unless the help says otherwise; parse_args checks them."""
    p = Parser(prog="rde_wcsac.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    on_off = argparse.BooleanOptionalAction
    g = p.add_argument_group("experiment").add_argument
    g("--env", "--env-id", dest="env", default="SafetyPointGoal1-v0",
      help=f"a Safety-Gymnasium id (the paper's: {', '.join(PAPER_TASKS)}; needs the safety stack), a built-in "
           f"speed-limit task ({', '.join(SPEED_LIMIT_TASKS)}) or a continuous gymnasium id (cost 0)")
    g("--exp-name", default="rde_wcsac", help="name used in the default run folder")
    g("--seed", type=integer, default=1, help="seed of python, numpy, torch and the environment")
    g("--cuda", action=on_off, default=True, help="use CUDA if available")
    g("--torch-deterministic", action=on_off, default=True, help="set torch.backends.cudnn.deterministic")
    g("--total-timesteps", type=integer, default=2_000_000, help="environment steps (Table 9: 100 epochs of 20000)")
    g = p.add_argument_group("SAC (defaults: Table 9)").add_argument
    g("--learning-starts", type=integer, default=500, help="initial steps of uniform random actions")
    g("--batch-size", type=integer, default=256, help="minibatch size")
    g("--buffer-size", type=integer, default=1_000_000, help="replay buffer capacity")
    g("--gamma", type=float, default=0.99, help="discount factor")
    g("--tau", type=float, default=0.005, help="target smoothing, applied every gradient step")
    g("--lr", type=float, default=1e-3, help="Adam learning rate of every network and temperature")
    g("--hidden-size", type=integer, default=256, help="units of each of the 2 hidden layers")
    g("--alpha-init", type=float, default=1.0, help="initial entropy temperature")
    g("--entropy-constraint", type=float, default=-1.0,
      help="target entropy per action dimension (WCSAC's code: target = this * dim(A))")
    g = p.add_argument_group("WCSAC (defaults: Table 9)").add_argument
    g("--cost-limit", type=float, default=25.0, help="cost limit per episode (Table 9: safety constraint)")
    g("--risk-level", type=float, default=0.5, help="alpha_risk of the CVaR in Eq. 1, in (0, 1]")
    g("--lambda-init", type=float, default=math.log(2),
      help="initial Lagrange multiplier lambda = softplus(raw) > 0 (WCSAC's code: softplus(0) = ln 2)")
    g("--lambda-lr", type=float, default=None,
      help="Adam learning rate of the multiplier; None: 50 x --lr (WCSAC's command line: lr * lr_s, lr_s 50)")
    g("--damping", type=float, default=10.0, help="the actor's penalty is (lambda - damping * mean(d - CVaR)) * "
      "CVaR (WCSAC's command line: damp_s 10)")
    g = p.add_argument_group("RDE (defaults: Table 9)").add_argument
    g("--num-members", type=integer, default=2, help="ensemble size N (1 = WCSAC or SR+WCSAC)")
    g("--replay-ratio", type=ratio, default=1.0, help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g("--reset-interval", type=integer, default=400_000,
      help="T_reset in gradient steps of one member; resets are T_reset/(N*RR) env steps apart; 0 = never")
    g("--beta", type=float, default=50.0, help="action-select coefficient of Eq. 2 and Eq. 3")
    # The paper does not give kappa. 0.5 weighs return and cost alike: where both critics prefer the
    # same proposal it is taken almost surely (beta = 50), where they disagree it is a fair coin.
    g("--kappa", type=float, default=0.5,
      help="mixing coefficient of p_safe (Sec. 5): 1 = reward only (Eq. 2), 0 = cost only (Eq. 3)")
    g = p.add_argument_group("evaluation, logging and checkpoints (ours, but the evaluation's epoch)").add_argument
    g("--eval-interval", type=integer, default=20_000, help="environment steps between evaluations (Table 9: epoch)")
    g("--eval-episodes", type=integer, default=5, help="episodes per evaluation")
    g("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g("--overwrite", action="store_true", help="replace the logs of another run in --log-dir (else refused)")
    g("--tensorboard", action=on_off, default=False, help="also write TensorBoard scalars (pip install tensorboard)")
    g("--progress-bar", action=on_off, default=True, help="show a progress bar")
    g("--threads", type=integer, default=0, help="torch's CPU threads; 0: as many as the cores other processes "
      "leave free, checked at every progress row (OMP_NUM_THREADS, where set, fixes the count)")
    g("--save-model", action=on_off, default=False, help="write the final weights to <log-dir>/model.pt")
    g("--checkpoint-interval", type=integer, default=100_000,
      help="env steps between checkpoints, each written at the next episode end; 0 = none")
    g("--checkpoint-buffer", choices=["yes", "no"], default="yes",
      help="keep the replay buffer in checkpoints ('no': a resumed run refills an empty buffer, which changes "
           "the algorithm)")
    g("--resume", metavar="RUN_DIR", default=None,
      help="continue the run in RUN_DIR from its checkpoint with its config.json (only --cuda and --progress-bar "
           "may differ)")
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
        if w.shape[-1] == 1:  # a critic's output: elementwise is several times faster on a CPU than a 1-column bmm
            return (x * w.transpose(-1, -2)).sum(-1, keepdim=True) + b
        return x @ w + b


def mlp(ens_shape, sizes):
    return nn.ModuleList(EnsembleLinear(ens_shape, i, o) for i, o in zip(sizes[:-1], sizes[1:]))


def forward_mlp(layers, x, member=None):
    *hidden, output = layers  # a list (slicing a ModuleList builds a new one, each call)
    for layer in hidden:
        x = layer(x, member).relu_()  # in place: the layer's output is not kept for its backward
    return output(x, member)


LOG_STD_MIN, LOG_STD_MAX = -5, 2
VAR_MIN, VAR_MAX = 1e-8, 1e8  # WCSAC's bounds on the variance of the discounted cost


def cvar_weight(risk_level):
    """pdf(Phi^-1(alpha_risk)) / alpha_risk of Eq. 1: CVaR = Q_c + weight * sqrt(V_c). 0 at alpha_risk = 1."""
    normal = torch.distributions.Normal(torch.tensor(0.0, dtype=torch.float64), 1.0)
    z = normal.icdf(torch.tensor(risk_level, dtype=torch.float64))
    return float(normal.log_prob(z).exp() / risk_level)


class Ensemble(nn.Module):
    """N WCSAC agents: tanh-Gaussian actors, twin reward critics with targets, safety critics (WCSAC's two nets,
    the mean Q_c and the variance V_c of the discounted cost, stacked as the twins are) with targets, entropy
    temperatures and Lagrange multipliers lambda = softplus(raw), the raw value trained, as in WCSAC's code."""

    def __init__(self, num_members, obs_dim, act_dim, hidden, action_low, action_high, alpha_init, lambda_init,
                 risk_level):
        super().__init__()
        self.num_members, self.alpha_init = num_members, alpha_init
        self.lambda_init = math.log(math.expm1(lambda_init))  # the raw value
        self.cvar_weight = cvar_weight(risk_level)
        self.actor = mlp((num_members,), [obs_dim, hidden, hidden, 2 * act_dim])  # mean and log-std
        self.critic = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])  # twins: dim 1
        self.critic_target = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])
        self.safety = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])  # dim 1: Q_c, V_c
        self.safety_target = mlp((num_members, 2), [obs_dim + act_dim, hidden, hidden, 1])
        self.critic_target.requires_grad_(False)
        self.safety_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.empty(num_members))
        self.lagrange = nn.Parameter(torch.empty(num_members))  # raw: lambda = softplus(raw)
        self.register_buffer("action_scale", torch.as_tensor((action_high - action_low) / 2, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((action_high + action_low) / 2, dtype=torch.float32))
        for k in range(num_members):
            self.init_member(k)

    @torch.no_grad()
    def init_member(self, k):
        """Draw member k afresh: actor, all critics, targets copied from them, temperature, multiplier."""
        for layer in [*self.actor, *self.critic, *self.safety]:
            layer.init_member(k)
        for target, source in self.target_pairs():
            target[k] = source[k]
        self.log_alpha[k] = math.log(self.alpha_init)
        self.lagrange[k] = self.lambda_init

    def multiplier(self):
        """The Lagrange multipliers lambda [N] = softplus(raw)."""
        return F.softplus(self.lagrange)

    def target_pairs(self):
        return zip([*self.critic_target.parameters(), *self.safety_target.parameters()],
                   [*self.critic.parameters(), *self.safety.parameters()])

    def act(self, obs, generator=None):
        """obs [B, obs] -> sampled actions [N, B, A], their log-probs [N, B], mean actions [N, B, A].
        The noise comes from `generator` (default: torch's global one)."""
        mean, log_std = forward_mlp(self.actor, obs).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        x = mean + log_std.exp() * noise
        y = torch.tanh(x)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)).sum(-1)  # tanh change of variables
        scale, bias = self.action_scale, self.action_bias
        return y * scale + bias, log_prob, torch.tanh(mean) * scale + bias

    @staticmethod
    def pairs(obs, action):
        """The critics' input from obs [B, obs] and actions [B, A] or [N, B, A] (one per member, then
        [N, 1, B, in]: both twins see the member's own actions)."""
        x = torch.cat([obs.expand(*action.shape[:-1], obs.shape[-1]), action], dim=-1)
        return x.unsqueeze(1) if x.dim() == 3 else x

    def q(self, obs, action, target=False, member=None):
        """Twin Q-values [N, 2, B]; with `member`, only that member's critic scores actions [B, A]: [2, B]."""
        return forward_mlp(self.critic_target if target else self.critic, self.pairs(obs, action), member).squeeze(-1)

    def qc(self, obs, action, target=False, member=None):
        """Mean Q_c and variance V_c of the discounted cost, each [N, B] ([B] with `member`), as `q`."""
        out = forward_mlp(self.safety_target if target else self.safety, self.pairs(obs, action), member)
        mean, var = out.squeeze(-1).unbind(-2)
        # WCSAC clamps softplus(.) to [1e-8, 1e8]; adding the floor instead keeps the gradient alive below it.
        return mean, (F.softplus(var) + VAR_MIN).clamp_max(VAR_MAX)

    def cvar(self, obs, action, member=None):
        """CVaR_alpha_risk of Eq. 1: Q_c + pdf(Phi^-1(alpha_risk)) / alpha_risk * sqrt(V_c)."""
        mean, var = self.qc(obs, action, member=member)
        return mean + self.cvar_weight * var.sqrt()

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in self.target_pairs():
            target.lerp_(source, tau)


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


def make_optimizers(ens, lr, lambda_lr):
    return {"actor": EnsembleAdam(ens.actor.parameters(), lr), "critic": EnsembleAdam(ens.critic.parameters(), lr),
            "safety": EnsembleAdam(ens.safety.parameters(), lr), "alpha": EnsembleAdam([ens.log_alpha], lr),
            "lambda": EnsembleAdam([ens.lagrange], lambda_lr)}


# ---------------------------------------------------------------------------------------------
# Replay buffer: one row per transition (obs, action, reward, cost, next_obs, terminated), kept on
# the training device, so that sampling a minibatch costs no host-device copy.
class ReplayBuffer:
    def __init__(self, capacity, obs_dim, act_dim, device):
        self.split = [obs_dim, act_dim, 1, 1, obs_dim, 1]
        self.data = torch.zeros(capacity, sum(self.split), device=device)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs, action, reward, cost, next_obs, terminated):
        row = np.concatenate([obs, action, [reward, cost], next_obs, [float(terminated)]]).astype(np.float32)
        self.data[self.pos] = torch.from_numpy(row)
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, batch_size):
        idx = torch.randint(0, self.size, (batch_size,), device=self.data.device)
        obs, action, reward, cost, next_obs, terminated = self.data[idx].split(self.split, dim=-1)
        return obs, action, reward.squeeze(-1), cost.squeeze(-1), next_obs, terminated.squeeze(-1)


# ---------------------------------------------------------------------------------------------
# RDE: the schedule of Alg. 1, the selection of Eq. 2 and Eq. 3 and the reset of one member (Sec. 3,
# Sec. 5). Pure functions of their arguments; rde_sac.py and rde_dqn.py carry the same copies.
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


def safe_selection_probs(q_values, cvar_values, beta, kappa):
    """p_safe of Sec. 5: kappa * p_select (Eq. 2 on Q) + (1 - kappa) * p_select^c, where p_select^c of Eq. 3
    takes the scale-free temperature of selection_probs: softmax(-beta * C / max|C|) = selection_probs(-C),
    the lowest CVaR the most likely. (Eq. 3 prints alpha_c = beta / max|C|, the slip of Eq. 2's alpha.)
    A convex mixture of two distributions, it inherits their scale invariance, uniformity at beta = 0
    and finiteness; both sum to 1, so it does."""
    return kappa * selection_probs(q_values, beta) + (1 - kappa) * selection_probs(-cvar_values, beta)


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


def reset_member(ens, optimizers, k):
    """Alg. 1, 'Reset theta_k': member k becomes as freshly built, networks, safety critic, targets, temperature,
    multiplier and optimizer state (Adam's moments and step count) included; no other member changes."""
    ens.init_member(k)
    for opt in optimizers.values():
        opt.reset_member(k)


@torch.no_grad()
def composite_action(ens, obs, beta, kappa, num_resets, deterministic=False, generator=None):
    """Alg. 1 with Sec. 5's selection: every member proposes a_t^i; the oldest member's critics score
    each proposal (min of its reward twins, its CVaR); one is sampled with p_safe, uniform before the
    first reset. Returns the action [A] and the chosen member [1], both on the device."""
    sampled, _, mean = ens.act(obs.unsqueeze(0), generator)
    proposals = (mean if deterministic else sampled).squeeze(1)  # [N, A]
    if ens.num_members == 1:  # p_select = [1]: the one proposal is the action, nothing to draw
        return proposals[0], torch.zeros(1, dtype=torch.long, device=obs.device)
    if num_resets == 0:
        p_select = torch.full((ens.num_members,), 1 / ens.num_members, device=obs.device)
    else:
        oldest = oldest_member(num_resets, ens.num_members)
        q = ens.q(obs, proposals, member=oldest).min(dim=0).values
        p_select = safe_selection_probs(q, ens.cvar(obs, proposals, member=oldest), beta, kappa)
        # A diverged critic's NaN must not reach multinomial (on CUDA: a device assert); RunLog.episode stops the run.
        p_select = torch.where(p_select.isfinite().all(), p_select, 1 / len(q))
    chosen = torch.multinomial(p_select, 1, generator=generator)
    return proposals[chosen].squeeze(0), chosen


# ---------------------------------------------------------------------------------------------
# WCSAC's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N').
# Every loss is [N] (one per member); shapes are [N, B] throughout, never [B, B].
def cost_budget(cost_limit, gamma, episode_length):
    """Per-step discounted budget d of WCSAC's code (from Safety Starter Agents' SAC-Lagrangian):
    d = cost_limit * (1 - gamma^T) / (1 - gamma) / T, the discounted sum of the episode's limit spread
    evenly over its T steps; d = cost_limit at gamma = 1."""
    discounted_steps = episode_length if gamma == 1 else (1 - gamma ** episode_length) / (1 - gamma)
    return cost_limit * discounted_steps / episode_length


def cost_targets(cost, next_qc, next_vc, qc, gamma, not_done):
    """WCSAC's distributional TD targets for C = c + gamma C': mean c + gamma Q_c'; variance
    E[C^2] - Q_c^2 = c^2 + 2 gamma c Q_c' + gamma^2 V_c' + gamma^2 Q_c'^2 - Q_c^2, clamped to [1e-8, 1e8].
    Departs from WCSAC's code, which masks only the mean at termination: both are masked here, since
    after a true termination C' = 0 (the variance target is then c^2 - Q_c^2)."""
    next_qc, next_vc = not_done * next_qc, not_done * next_vc
    mean = cost + gamma * next_qc
    var = cost.pow(2) + 2 * gamma * cost * next_qc + gamma ** 2 * next_vc + gamma ** 2 * next_qc.pow(2) - qc.pow(2)
    return mean, var.clamp(VAR_MIN, VAR_MAX)


def gaussian_w2(mean, var, target_mean, target_var):
    """Squared 2-Wasserstein distance between N(mean, var) and N(target_mean, target_var):
    (m - m')^2 + v + v' - 2 sqrt(v v') = (m - m')^2 + (sqrt v - sqrt v')^2 (the second form is >= 0
    in floating point too). WCSAC's loss is half of it; the 1/2 is dropped as for the reward critics."""
    return (mean - target_mean).pow(2) + (var.sqrt() - target_var.sqrt()).pow(2)


def critic_loss(ens, batch, gamma):
    """Twin reward critics as in rde_sac.py and the safety critic's W2 loss, on one next action a'."""
    obs, action, reward, cost, next_obs, terminated = batch
    with torch.no_grad():
        next_action, next_log_prob, _ = ens.act(next_obs)
        next_q = ens.q(next_obs, next_action, target=True).min(dim=1).values  # [N, B]
        alpha = ens.log_alpha.exp().unsqueeze(-1)
        # Bootstrap through time-limit truncation: only true termination stops the return.
        target = reward + gamma * (1 - terminated) * (next_q - alpha * next_log_prob)
        next_qc, next_vc = ens.qc(next_obs, next_action, target=True)
    q = ens.q(obs, action)  # [N, 2, B]
    qc, vc = ens.qc(obs, action)  # [N, B] each
    qc_target, vc_target = cost_targets(cost, next_qc, next_vc, qc.detach(), gamma, 1 - terminated)
    qc_loss = gaussian_w2(qc, vc, qc_target, vc_target).mean(dim=-1)
    cvar = (qc + ens.cvar_weight * vc.sqrt()).detach()  # [N, B]: CVaR of the buffer's (s, a)
    return (q - target.unsqueeze(1)).pow(2).mean(dim=-1).sum(dim=-1), q.mean(dim=(1, 2)), qc_loss, cvar


def actor_alpha_loss(ens, obs, target_entropy, damp=0.0):
    """WCSAC's actor: max Q + entropy - (lambda - damp) * CVaR(s, pi(s)), damp [N] the damping term of WCSAC's code
    (it weakens the penalty while the buffer's CVaR is under budget, strengthens it over); SAC's temperature."""
    action, log_prob, _ = ens.act(obs)
    ens.critic.requires_grad_(False)  # the actor loss trains the actor only
    ens.safety.requires_grad_(False)
    q = ens.q(obs, action).min(dim=1).values  # [N, B]
    cvar = ens.cvar(obs, action)  # [N, B]
    ens.critic.requires_grad_(True)
    ens.safety.requires_grad_(True)
    alpha = ens.log_alpha.exp().detach().unsqueeze(-1)
    actor_loss = (alpha * log_prob - q + (ens.multiplier().detach() - damp).unsqueeze(-1) * cvar).mean(dim=-1)
    alpha_loss = -(ens.log_alpha.unsqueeze(-1) * (log_prob.detach() + target_entropy)).mean(dim=-1)
    return actor_loss, alpha_loss


def lambda_loss(ens, cvar, budget):
    """WCSAC's multiplier loss lambda * (d - CVaR(s, a)) on the buffer's (s, a): descending it raises lambda
    while the CVaR exceeds the per-step budget d and lowers it while under."""
    return (ens.multiplier().unsqueeze(-1) * (budget - cvar)).mean(dim=-1)


def multiplier_step(ens, optimizer, cvar, budget):
    """One Adam step of the multipliers on lambda_loss, through softplus as in WCSAC's code (under budget raw drifts
    down without bound, and lambda then takes long to come back: docs/departures.md)."""
    optimizer.zero_grad(set_to_none=True)
    lambda_loss(ens, cvar, budget).sum().backward()
    optimizer.step()


STATS = ["qf_loss", "qf_value", "actor_loss", "alpha_loss", "qc_loss", "cvar"]  # wcsac_update's, in progress.csv


def wcsac_update(ens, optimizers, batch, gamma, tau, target_entropy, budget, damping=0.0):
    """One gradient step of every member. Returns detached per-member STATS [6, N] (no host sync)."""
    qf_loss, qf_value, qc_loss, cvar = critic_loss(ens, batch, gamma)
    optimizers["critic"].zero_grad(set_to_none=True)
    optimizers["safety"].zero_grad(set_to_none=True)
    (qf_loss.sum() + qc_loss.sum()).backward()
    optimizers["critic"].step()
    optimizers["safety"].step()
    damp = damping * (budget - cvar).mean(dim=-1)  # [N]: WCSAC's damp_s * mean(d - CVaR) on the buffer's (s, a)
    actor_loss, alpha_loss = actor_alpha_loss(ens, batch[0], target_entropy, damp)
    optimizers["actor"].zero_grad(set_to_none=True)
    optimizers["alpha"].zero_grad(set_to_none=True)
    (actor_loss.sum() + alpha_loss.sum()).backward()
    optimizers["actor"].step()
    optimizers["alpha"].step()
    multiplier_step(ens, optimizers["lambda"], cvar, budget)  # on the CVaR before the critic step: WCSAC's one graph
    ens.update_targets(tau)  # target update period 1 (Table 9)
    return torch.stack([qf_loss, qf_value, actor_loss, alpha_loss, qc_loss, cvar.mean(dim=-1)]).detach()


@torch.no_grad()
def evaluate(ens, env, episodes, beta, kappa, gamma, num_resets, device, seed, global_step):
    """The composite agent with mean actions, proposals sampled from p_safe as in training. Its random
    draws come from a generator of its own, seeded by (seed, step), so that how often and how long one
    evaluates never changes the training run. Returns the evaluation row, with the safety critics' error
    where it steers the multiplier: the discounted cost met from each episode's first state and action
    against the critics' Q_c and CVaR there (means over members and episodes; ours, not the paper's)."""
    generator = torch.Generator(device).manual_seed(episode_seed(seed, 1, global_step))
    returns, costs, met, critic_qc, critic_cvar = [], [], [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 1, global_step, i))
        done, ret, cost, discounted, t = False, 0.0, 0.0, 0.0, 0
        while not done:
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
            action, _ = composite_action(ens, obs_t, beta, kappa, num_resets, deterministic=True, generator=generator)
            if t == 0:
                critic_qc.append(ens.qc(obs_t[None], action[None])[0].mean().item())
                critic_cvar.append(ens.cvar(obs_t[None], action[None]).mean().item())
            obs, reward, terminated, truncated, info = env.step(action.cpu().numpy())
            c = float(info.get("cost", 0.0))
            ret, cost, discounted = ret + float(reward), cost + c, discounted + gamma ** t * c
            t, done = t + 1, terminated or truncated
        returns.append(ret)
        costs.append(cost)
        met.append(discounted)
    return {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "cost_mean": float(np.mean(costs)), "cost_std": float(np.std(costs)),
            "discounted_cost": float(np.mean(met)), "critic_qc": float(np.mean(critic_qc)),
            "critic_cvar": float(np.mean(critic_cvar))}


# ---------------------------------------------------------------------------------------------
# Algorithm 1. The edges it calls (arguments, environments, the run folder, logs, checkpoints) follow it.
def main(argv=None):
    args = parse_args(argv)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    env, eval_env = make_env(args.env_id), make_env(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N, rr = args.num_members, exact_ratio(args.replay_ratio)
    # T of the budget conversion: the time limit (1000 in Safety Gym and the MuJoCo tasks).
    args.episode_length = (env.spec.max_episode_steps if env.spec else None) or 1000
    args.cost_budget = cost_budget(args.cost_limit, args.gamma, args.episode_length)
    args.target_entropy = args.entropy_constraint * act_dim  # Table 9's -1 per action dimension, as WCSAC's code
    # Alg. 1: initialise N agents (theta_1..theta_N) and the replay buffer D.
    ens = Ensemble(N, obs_dim, act_dim, args.hidden_size, env.action_space.low, env.action_space.high,
                   args.alpha_init, args.lambda_init, args.risk_level).to(device)
    optimizers = make_optimizers(ens, args.lr, args.lambda_lr)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    # Everything the loop carries from step to step, in one place: a checkpoint saves it whole.
    loop = SimpleNamespace(global_step=0, grad_step=0, num_resets=0, episode=0, ep_return=0.0, ep_length=0,
                           ep_cost=0.0, cumulative_cost=0.0, stats_sum=torch.zeros(len(STATS), N, device=device),
                           stats_count=0, chosen_counts=torch.zeros(N, dtype=torch.long, device=device),
                           checkpointed_at=0, rows={"progress": 0, "evals": 0, "resets": 0})
    if args.resume:  # before anything is written: a checkpoint that cannot be used leaves the folder as it was
        loop = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"), ens, optimizers, rb,
                               args.checkpoint_interval, loop)
    log = RunLog(args, device, loop, {
        "progress": ["global_step", "grad_step", "episodic_return", "episodic_cost", "cumulative_cost",
                     "episodic_length", "SPS", *STATS, "oldest", *[f"alpha_{k}" for k in range(N)],
                     *[f"lambda_{k}" for k in range(N)], *[f"p_select_{k}" for k in range(N)]],
        "evals": ["global_step", "return_mean", "return_std", "cost_mean", "cost_std", "discounted_cost",
                  "critic_qc", "critic_cvar"],
        "resets": ["global_step", "grad_step", "member"]},
        STATS, f"{args.method} on {args.env} ({args.env_id}), N={N}, RR={args.replay_ratio}, kappa={args.kappa}, "
               f"budget d={args.cost_budget:.4f}/step, device={device}",
        "--total-timesteps 200000 --reset-interval 40000")
    checkpoint = os.path.join(log.run_dir, "checkpoint.pt")
    try:
        reset_due(ens, optimizers, loop, args.reset_interval, rr, log)  # a checkpoint comes before its step's resets
        obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
        while loop.global_step < args.total_timesteps:
            loop.global_step += 1
            t = loop.global_step
            # Alg. 1: a_t^i ~ pi_i(.|s_t) for every member; sample a_t with p_safe (Sec. 5).
            if t <= args.learning_starts:
                action = np.random.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            else:
                action, chosen = composite_action(ens, torch.as_tensor(obs, dtype=torch.float32, device=device),
                                                  args.beta, args.kappa, loop.num_resets)
                action = action.cpu().numpy()  # the step's one host sync
                loop.chosen_counts[chosen] += 1
                if not np.isfinite(action).all():
                    log.stop(loop, f"the action of member {int(chosen)}")
            # Alg. 1: execute a_t, store the transition (with its cost) in D.
            next_obs, reward, terminated, truncated, info = env.step(action)
            cost = float(info.get("cost", 0.0))
            rb.add(obs, action, reward, cost, next_obs, terminated)
            obs, loop.ep_return, loop.ep_length = next_obs, loop.ep_return + float(reward), loop.ep_length + 1
            loop.ep_cost, loop.cumulative_cost = loop.ep_cost + cost, loop.cumulative_cost + cost
            # Alg. 1: for j = 1..RR, sample a minibatch and update theta_1..theta_N on it.
            while loop.grad_step < num_updates_due(t, args.learning_starts, rr):
                loop.stats_sum += wcsac_update(ens, optimizers, rb.sample(args.batch_size), args.gamma, args.tau,
                                               args.target_entropy, args.cost_budget, args.damping)
                loop.stats_count, loop.grad_step = loop.stats_count + 1, loop.grad_step + 1
            if terminated or truncated:
                alpha, lam = ens.log_alpha.detach().exp().tolist(), ens.multiplier().detach().tolist()
                log.episode(loop, {"episodic_cost": loop.ep_cost, "cumulative_cost": loop.cumulative_cost,
                                   **{f"alpha_{k}": a for k, a in enumerate(alpha)},
                                   **{f"lambda_{k}": v for k, v in enumerate(lam)}})
                loop.episode, loop.ep_cost = loop.episode + 1, 0.0
                obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if t % args.eval_interval == 0 or t == args.total_timesteps:
                start = time.time()
                log.evaluation(loop, evaluate(ens, eval_env, args.eval_episodes, args.beta, args.kappa, args.gamma,
                                              loop.num_resets, device, args.seed, t), time.time() - start)
            # Checkpoints fall on episode ends, so that a resumed run starts where this one would go on.
            if ((terminated or truncated) and args.checkpoint_interval
                    and t // args.checkpoint_interval > loop.checkpointed_at // args.checkpoint_interval):
                loop.checkpointed_at = t
                save_checkpoint(checkpoint, ens, optimizers, rb, loop, args.checkpoint_buffer == "yes")
            if t == args.total_timesteps and args.save_model:
                save_model(os.path.join(log.run_dir, "model.pt"), ens, args)
            reset_due(ens, optimizers, loop, args.reset_interval, rr, log)
            log.step(loop)
    except KeyboardInterrupt:
        print(f"\ninterrupted; logs so far are in {log.run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        log.close()
    env.close()
    eval_env.close()
    return log.run_dir


def reset_due(ens, optimizers, loop, reset_interval, rr, log):
    """Alg. 1, 'if t % (T_reset / N) == 0: reset theta_k, k <- (k + 1) % N': every reset due by env step t."""
    while loop.num_resets < num_resets_due(loop.global_step, reset_interval, ens.num_members, rr):
        k = oldest_member(loop.num_resets, ens.num_members)  # theta_k: the member reset longest ago
        reset_member(ens, optimizers, k)
        loop.num_resets += 1
        log.reset(loop, k)


# ---------------------------------------------------------------------------------------------
# The edges: arguments, environments, the run folder, logs and checkpoints.
def parse_args(argv=None):
    """The command line (or, with --resume, the run's config.json), every value checked: one line, exit 2."""
    p = arguments()
    args = p.parse_args(argv)
    if args.resume:
        args = resumed(p, args, "rde_wcsac")
    for name in ["total_timesteps", "batch_size", "buffer_size", "hidden_size", "num_members", "eval_interval",
                 "eval_episodes"]:
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.replay_ratio > 0:
        p.error(f"--replay-ratio must be > 0, got {args.replay_ratio}")
    if args.reset_interval < 0 or args.learning_starts < 0 or args.checkpoint_interval < 0:
        p.error("--reset-interval, --learning-starts and --checkpoint-interval must be >= 0")
    if not (0 <= args.gamma <= 1 and 0 < args.tau <= 1 and 0 < args.alpha_init < math.inf):
        p.error("need 0 <= --gamma <= 1, 0 < --tau <= 1 and --alpha-init > 0")
    args.lambda_lr = 50 * args.lr if args.lambda_lr is None else args.lambda_lr  # WCSAC's command line: lr_s 50
    if not (0 < args.lr < math.inf and 0 < args.lambda_lr < math.inf and math.isfinite(args.beta)):
        p.error(f"--lr and --lambda-lr must be > 0 (finite, as --beta), got {args.lr}, {args.lambda_lr}, {args.beta}")
    if not (0 < args.risk_level <= 1 and 0 <= args.kappa <= 1):
        p.error(f"need 0 < --risk-level <= 1 and 0 <= --kappa <= 1, got {args.risk_level} and {args.kappa}")
    if not (0 <= args.cost_limit < math.inf and 0 < args.lambda_init < math.inf and math.isfinite(args.damping)):
        p.error("need finite --cost-limit >= 0, --lambda-init > 0 (softplus never reaches 0) and --damping")
    if args.threads < 0:
        p.error(f"--threads must be >= 0, got {args.threads}")
    if not 0 <= args.seed < 2**32:
        p.error(f"--seed must lie in [0, 2**32), got {args.seed}")
    args.env_id = resolve_env_id(args.env, p.error)
    args.script, args.method = "rde_wcsac", method_name("WCSAC", args.num_members, args.reset_interval)
    if args.tensorboard:
        try:
            import torch.utils.tensorboard  # noqa: F401
        except ImportError:
            p.error("--tensorboard needs the tensorboard package: pip install tensorboard")
    return args


# The paper's tasks are Safety Gym's (Sec. 5, Table 9), as Safety-Gymnasium ids, made with safety_gymnasium.make
# (gym.make's checker rejects their 6-tuple step). The package pins gymnasium 0.28.1 and mujoco 2.3.3 and needs
# Python 3.10: it lives in an environment of its own (setup_safety.sh). Built in for the main stack, and named so
# that no Safety-Gymnasium id can mean them: speed-limit tasks on gymnasium's MuJoCo tasks (cost 1 in a step whose
# speed exceeds the threshold of Safety-Gymnasium's velocity task). Every step reports info["cost"].
PAPER_TASKS = ["SafetyPointGoal1-v0", "SafetyPointButton1-v0", "SafetyCarGoal1-v0"]  # Fig. 6 (a)-(c)
# Safety-Gymnasium 1.0.0's ids: navigation (robot, task, level) and velocity tasks, for the stack without it.
SAFETY_GYMNASIUM_ID = re.compile(r"Safety(Point|Car|Doggo|Racecar|Ant)(Goal|Button|Push|Circle|Race|Run|FadingEasy|"
                                 r"FadingHard)[0-2](Vision|Debug)?-v0|Safety(Ant|HalfCheetah|Hopper|Humanoid|Swimmer|"
                                 r"Walker2d)Velocity-v[01]")
SPEED_LIMIT_TASKS = {  # name: (gymnasium task, speed threshold of Safety-Gymnasium's v1 velocity task, the speed)
    "HalfCheetahSpeedLimit": ("HalfCheetah", 3.2096, "forward"), "HopperSpeedLimit": ("Hopper", 0.7402, "forward"),
    "Walker2dSpeedLimit": ("Walker2d", 2.3415, "forward"), "AntSpeedLimit": ("Ant", 2.6222, "planar"),
    "PendulumSpeedLimit": ("Pendulum", 4.0, "angular")}  # Pendulum: ours, a quick test task
RENAMED = {f"Safety{task}Velocity": f"{task}SpeedLimit" for task in ["HalfCheetah", "Hopper", "Walker2d", "Ant",
                                                                      "Pendulum"]}  # the built-in tasks' old names


def velocity_cost(kind, threshold, obs, info):
    """1.0 in a step whose speed exceeds the threshold, else 0.0: the forward velocity (signed, as
    Safety-Gymnasium's: running backwards costs nothing), Ant's planar speed, Pendulum's |theta_dot|."""
    if kind == "forward":
        speed = info["x_velocity"]
    elif kind == "planar":
        speed = math.hypot(info["x_velocity"], info["y_velocity"])
    else:
        speed = abs(float(obs[2]))  # Pendulum's observation is (cos theta, sin theta, theta_dot)
    return float(speed > threshold)


class VelocityCost(gym.Wrapper):
    def __init__(self, env, threshold, kind):
        super().__init__(env)
        self.threshold, self.kind = threshold, kind

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": velocity_cost(self.kind, self.threshold, obs, info)}


class SafetyGymnasiumStep(gym.Wrapper):
    """safety_gymnasium's step returns (obs, reward, cost, terminated, truncated, info); ours has five."""

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(cost)}


def resolve_env_id(name, error):
    """What make_env takes: a speed-limit task's name, 'safety_gymnasium:<id>' for a Safety-Gymnasium task, or a
    gymnasium id with continuous actions; anything else is one line through `error`."""
    if name in SPEED_LIMIT_TASKS:
        return name
    try:
        import safety_gymnasium
        from safety_gymnasium.utils.registration import safe_registry
    except ImportError:
        safe_registry = None  # the main stack
    if safe_registry is not None and name in safe_registry:
        env, kind = safety_gymnasium.make(name), "safety_gymnasium:"
    elif name.startswith("Safety") and safe_registry is None and SAFETY_GYMNASIUM_ID.fullmatch(name):
        error(f"{name} is a Safety-Gymnasium task, which needs the safety stack (Python 3.10, gymnasium 0.28.1): "
              f"bash setup_safety.sh, then run with .venv-safety/bin/python; built in here: "
              f"{', '.join(SPEED_LIMIT_TASKS)}")
    elif name in gym.registry and not name.startswith("Safety"):
        try:
            env, kind = gym.make(name), ""
        except Exception as e:  # e.g. an optional dependency of that environment is missing
            error(f"cannot make {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    elif name in RENAMED:
        error(f"the built-in {name} is now {RENAMED[name]}, so that no Safety-Gymnasium id (such as "
              f"{name}-v1) can be taken for it")
    else:
        known = [*SPEED_LIMIT_TASKS, *PAPER_TASKS, *(safe_registry or []),
                 *(i for i in gym.registry if not i.startswith("Safety"))]
        error(f"unknown environment '{name}'{did_you_mean(name, known)}; a Safety-Gymnasium id (the paper's: "
              f"{', '.join(PAPER_TASKS)}), a built-in speed-limit task ({', '.join(SPEED_LIMIT_TASKS)}) or a "
              f"gymnasium id with continuous actions")
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box):
        error(f"{name} has no continuous action space; SAC needs one")
    return kind + name


def make_env(env_id):
    if env_id in SPEED_LIMIT_TASKS:  # on MuJoCo v5 on gymnasium 1.x, v4 on 0.28 (the safety stack); Pendulum-v1
        task, threshold, kind = SPEED_LIMIT_TASKS[env_id]
        task = next(i for i in (f"{task}-v5", f"{task}-v4", f"{task}-v1") if i in gym.registry)
        env = VelocityCost(gym.make(task), threshold, kind)
    elif env_id.startswith("safety_gymnasium:"):
        import safety_gymnasium
        env = SafetyGymnasiumStep(safety_gymnasium.make(env_id[len("safety_gymnasium:"):]))
    else:
        env = gym.make(env_id)  # no cost in info: cost 0
    return gym.wrappers.FlattenObservation(env)


def episode_seed(*keys):
    """The environment seed of one episode, from (run seed, 0 = training / 1 = evaluation, index...):
    every episode is seeded, so a resumed run meets the same episodes as an uninterrupted one."""
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


def save_checkpoint(path, ens, optimizers, rb, loop, with_buffer):
    """The whole run state, written to a temporary file and renamed: the previous checkpoint stays whole until
    this one is."""
    state = {"script": "rde_wcsac", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()}, "loop": vars(loop),
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # a copy of the filled rows: a slice would be saved with the whole capacity behind it
             "buffer": {"data": rb.data[:rb.size].to("cpu", copy=True), "pos": rb.pos} if with_buffer else None}
    with open(path + ".tmp", "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)


def load_checkpoint(path, ens, optimizers, rb, checkpoint_interval, fresh):
    """Restore a checkpoint into freshly built objects; returns the loop state. Exits with one line
    if the file is missing, truncated, corrupt, or from another script or ensemble size."""
    state = read_checkpoint(path, "rde_wcsac", ens.num_members, checkpoint_interval)
    if set(state.get("loop") or {}) != set(vars(fresh)):  # the loop state `fresh` is what this version's main carries
        usage_error(f"{path} was written by another version of rde_wcsac.py (its loop state differs); resume it "
                    f"with that version")
    try:
        ens.load_state_dict(state["ensemble"])
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        if state["buffer"] is not None:
            n = len(state["buffer"]["data"])
            rb.data[:n], rb.size, rb.pos = state["buffer"]["data"], n, state["buffer"]["pos"]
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
