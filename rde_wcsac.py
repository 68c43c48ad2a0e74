"""RDE+WCSAC: Reset with Deep Ensemble agents on top of Worst-Case SAC, for safe RL.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep Ensemble Agents", NeurIPS
2023, Sec. 5. N WCSAC agents (Yang et al., AAAI 2021: SAC with a Gaussian safety critic whose CVaR, Eq. 1, a Lagrange
multiplier keeps under a cost limit) share a buffer, are reset in turn (Sec. 3.1) and act as one by p_safe = kappa
p_select + (1 - kappa) p_select^c (Eq. 2 on the oldest's Q, Eq. 3 on its CVaR). The RDE section lifts out whole
(docs/porting.md): selection_probs, safe_selection_probs, draw_member, num_*_due, members_due, oldest_member. Run:

    .venv-safety/bin/python rde_wcsac.py --env SafetyPointGoal1-v0         # RDE+WCSAC (first: bash setup_safety.sh)
    .venv-safety/bin/python rde_wcsac.py --env SafetyPointGoal1-v0 --num-members 1                      # SR+WCSAC
    .venv-safety/bin/python rde_wcsac.py --env SafetyPointGoal1-v0 --num-members 1 --reset-interval 0   # WCSAC
"""
import argparse
import contextlib
import csv
import difflib
import fcntl
import io
import json
import math
import os
import random
import signal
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
    """Every flag with its default (Table 9's unless the help says otherwise) and, in its type, the values it takes."""
    p = Parser(prog="rde_wcsac.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    on_off, count, positive = argparse.BooleanOptionalAction, number(int, 0), number(float, 0, above=True)
    g = p.add_argument_group("experiment").add_argument
    g("--env", "--env-id", dest="env", default="SafetyPointGoal1-v0", help=f"a Safety-Gymnasium id (Fig. 6: "
      f"{', '.join(PAPER_TASKS)}), a speed-limit task ({', '.join(SPEED_LIMIT_TASKS)}) or a gymnasium id (cost 0)")
    g("--exp-name", default="rde_wcsac", help="name used in the default run folder")
    g("--seed", type=number(int, 0, 2**32 - 1), default=1, help="seed of python, numpy, torch and the environment")
    g("--cuda", action=on_off, default=True, help="use CUDA if available")
    g("--total-timesteps", type=number(int, 1), default=2_000_000, help="env steps (Table 9: 100 epochs of 20000)")
    g = p.add_argument_group("WCSAC (defaults: Table 9)").add_argument
    g("--learning-starts", type=count, default=500, help="initial steps of uniform random actions")
    g("--batch-size", type=number(int, 1), default=256, help="minibatch size")
    g("--buffer-size", type=number(int, 1), default=1_000_000, help="replay buffer capacity")
    g("--gamma", type=number(float, 0, 1), default=0.99, help="discount factor")
    g("--tau", type=number(float, 0, 1, above=True), default=0.005, help="target smoothing, every gradient step")
    g("--lr", type=positive, default=1e-3, help="Adam learning rate of every network and temperature")
    g("--hidden-size", type=number(int, 1), default=256, help="units of each of the 2 hidden layers")
    g("--alpha-init", type=positive, default=1.0, help="initial entropy temperature")
    g("--entropy-constraint", type=number(), default=-1.0, help="target entropy per action dimension (WCSAC's code)")
    g("--cost-limit", type=number(float, 0), default=25.0, help="cost limit per episode (Table 9: safety constraint)")
    g("--risk-level", type=number(float, 0, 1, above=True), default=0.5, help="alpha_risk of the CVaR in Eq. 1")
    g("--lambda-init", type=positive, default=math.log(2), help="initial Lagrange multiplier (WCSAC's softplus(0))")
    g("--lambda-lr", type=positive, help="the multiplier's Adam learning rate; None: 50 x --lr (WCSAC's lr_s 50)")
    g("--damping", type=number(), default=10.0, help="WCSAC's damp_s: penalty (lambda - damp_s mean(d - CVaR)) CVaR")
    g("--cost-control", choices=COST_CONTROLS, default="wcsac", help="wcsac: WCSAC's code; clip: max(0, lambda - "
      "damp) (ours); ensemble: clip on the members' largest CVaR (ours); pid: Stooke et al. 2020, Alg. 2 (see docs)")
    g("--pid-gains", type=number(float, 0), nargs=3, default=[0.1, 0.01, 0.0], metavar="K", help="pid's K_p K_i K_d")
    g = p.add_argument_group("RDE (defaults: Table 9)").add_argument
    g("--num-members", type=number(int, 1), default=2, help="ensemble size N (1 = WCSAC or SR+WCSAC)")
    g("--replay-ratio", type=positive, default=1.0, help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g("--reset-interval", type=count, default=400_000, help="T_reset, gradient steps of one member; 0 = never")
    g("--beta", type=number(), default=50.0, help="action-select coefficient of Eq. 2 and Eq. 3")
    g("--kappa", type=number(float, 0, 1), default=0.5, help="p_safe's mix (Sec. 5 gives none): 1 = Eq. 2, 0 = Eq. 3")
    g = p.add_argument_group("evaluation, logging and checkpoints (ours, but the evaluation's epoch)").add_argument
    g("--eval-interval", type=number(int, 1), default=20_000, help="env steps between evaluations (Table 9: epoch)")
    g("--eval-episodes", type=number(int, 1), default=5, help="episodes per evaluation")
    g("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g("--progress-bar", action=on_off, default=True, help="show a progress bar")
    g("--threads", type=count, default=0, help="torch's CPU threads; 0: the cores other processes leave free")
    g("--checkpoint-interval", type=count, default=100_000, help="env steps per checkpoint (at episode ends); 0: none")
    g("--resume", metavar="RUN_DIR", help="continue RUN_DIR's run, its own flags but --cuda, --progress-bar")
    return p


# ---------------- networks, batched over the ensemble: weights [N, (2,) in, out], one product per layer for all members
class EnsembleLinear(nn.Module):
    """A linear layer per member: y[k] = x[k] @ W[k] + b[k]; x may omit the member dims."""
    def __init__(self, ens_shape, in_features, out_features):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(*ens_shape, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(*ens_shape, 1, out_features))

    def init_member(self, k):  # every member's parameters are drawn here, so a reset re-draws one slice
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
    """N WCSAC agents: tanh-Gaussian actors, twin critics, safety critics (twin Q_c, V_c), targets, alpha, lambda."""
    def __init__(self, num_members, obs_dim, act_dim, hidden, action_low, action_high, alpha_init, lambda_init,
                 risk_level, cost_control="wcsac"):
        super().__init__()
        self.num_members, self.alpha_init, self.cost_control = num_members, alpha_init, cost_control
        self.lambda_init, self.cvar_weight = math.log(math.expm1(lambda_init)), cvar_weight(risk_level)  # raw
        sizes, twins = [obs_dim + act_dim, hidden, hidden, 1], (num_members, 2)  # twins: dim 1
        self.actor = mlp((num_members,), [obs_dim, hidden, hidden, 2 * act_dim])  # mean and log-std
        self.critic, self.critic_target = mlp(twins, sizes), mlp(twins, sizes).requires_grad_(False)
        self.safety, self.safety_target = mlp(twins, sizes), mlp(twins, sizes).requires_grad_(False)  # Q_c, V_c
        self.log_alpha, self.lagrange = nn.Parameter(torch.empty(num_members)), nn.Parameter(torch.empty(num_members))
        self.register_buffer("pid", torch.zeros(3, num_members))  # --cost-control pid: I, last J_c, lambda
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
        self.log_alpha[k], self.lagrange[k] = math.log(self.alpha_init), self.lambda_init
        self.pid[0::2, k] = 0.0  # its PID's integral and lambda; the last episode's cost stays (the composite's)

    def multiplier(self):  # the Lagrange multipliers lambda [N]: softplus(lagrange), or the PID's
        return self.pid[2] if self.cost_control == "pid" else nn.functional.softplus(self.lagrange)

    def target_pairs(self):
        return zip([*self.critic_target.parameters(), *self.safety_target.parameters()],
                   [*self.critic.parameters(), *self.safety.parameters()])

    def act(self, obs, generator=None):
        """obs [B, obs] -> sampled actions [N, B, A], their log-probs [N, B], mean actions [N, B, A]."""
        mean, log_std = forward_mlp(self.actor, obs).chunk(2, dim=-1)
        log_std = -5 + 0.5 * (2 - -5) * (torch.tanh(log_std) + 1)  # squashed into [-5, 2], as CleanRL's SAC
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        y, scale, bias = torch.tanh(mean + log_std.exp() * noise), self.action_scale, self.action_bias
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(scale * (1 - y.pow(2)) + 1e-6)).sum(-1)  # tanh change of variables
        return y * scale + bias, log_prob, torch.tanh(mean) * scale + bias

    def twin_forward(self, nets, obs, action, member):
        """Twin nets at obs [B, obs] and actions [B, A] or [N, B, A] (input [N, 1, B, in]: twins share them)."""
        x = torch.cat([obs.expand(*action.shape[:-1], obs.shape[-1]), action], dim=-1)
        return forward_mlp(nets, x.unsqueeze(1) if x.dim() == 3 else x, member).squeeze(-1)

    def q(self, obs, action, target=False, member=None):
        """Twin Q-values [N, 2, B] of obs [B, obs] and actions [B, A] or [N, B, A]; `member`: its alone, [2, B]."""
        return self.twin_forward(self.critic_target if target else self.critic, obs, action, member)

    def qc(self, obs, action, target=False, member=None):
        """Mean Q_c and variance V_c of the discounted cost, each [N, B] ([B] with `member`), as `q`."""
        mean, var = self.twin_forward(self.safety_target if target else self.safety, obs, action, member).unbind(-2)
        # WCSAC clamps softplus(.) to [1e-8, 1e8]; adding the floor instead keeps the gradient alive below it.
        return mean, (nn.functional.softplus(var) + VAR_MIN).clamp_max(VAR_MAX)

    def cvar(self, obs, action, member=None):
        """CVaR_alpha_risk of Eq. 1: Q_c + pdf(Phi^-1(alpha_risk)) / alpha_risk * sqrt(V_c)."""
        mean, var = self.qc(obs, action, member=member)
        return mean + self.cvar_weight * var.sqrt()

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in self.target_pairs():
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


def make_optimizers(ens, lr, lambda_lr):
    return {**{name: EnsembleAdam(getattr(ens, name).parameters(), lr) for name in ("actor", "critic", "safety")},
            "alpha": EnsembleAdam([ens.log_alpha], lr), "lambda": EnsembleAdam([ens.lagrange], lambda_lr)}


# ----------------- replay buffer: a row per transition (obs, action, reward, cost, next_obs, terminated), on the device
class ReplayBuffer:
    def __init__(self, capacity, obs_dim, act_dim, device):
        self.split = [obs_dim, act_dim, 1, 1, obs_dim, 1]
        check_memory(capacity * sum(self.split) * 4, device)  # float32 rows, before they are allocated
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


def safe_selection_probs(q_values, cvar_values, beta, kappa):
    """p_safe of Sec. 5: kappa * p_select (Eq. 2 on Q) + (1 - kappa) * p_select^c, p_select^c of Eq. 3 with Eq. 2's
    scale-free temperature (Eq. 3 prints alpha_c = beta / max|C|, Eq. 2's slip): selection_probs(-C), the lowest CVaR
    the most likely. A convex mixture of two distributions: scale-free, uniform at beta = 0 and finite as they are."""
    return kappa * selection_probs(q_values, beta) + (1 - kappa) * selection_probs(-cvar_values, beta)


# ----------------------------------------------------------- the RDE section at work on this script's ensemble and loop
def reset_member(ens, optimizers, k):
    """Alg. 1, 'Reset theta_k': member k as freshly built (networks, targets, temperature, multiplier, Adam's state)."""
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
def composite_action(ens, obs, beta, kappa, num_resets, deterministic=False, generator=None):
    """Alg. 1 with Sec. 5's selection: every member proposes a_t^i, the oldest member's critics score them (min of its
    twins, its CVaR), one is drawn with p_safe, uniform before the first reset. Returns action [A], member [1]."""
    sampled, _, mean = ens.act(obs.unsqueeze(0), generator)
    proposals = (mean if deterministic else sampled).squeeze(1)  # [N, A]
    if ens.num_members == 1:  # p_select = [1]: the one proposal is the action, nothing to draw
        return proposals[0], torch.zeros(1, dtype=torch.long, device=obs.device)
    oldest = oldest_member(num_resets, ens.num_members)
    q = ens.q(obs, proposals, member=oldest).min(dim=0).values
    p_safe = safe_selection_probs(q, ens.cvar(obs, proposals, member=oldest), beta, kappa)
    _, chosen = draw_member(p_safe, num_resets, generator)
    return proposals[chosen].squeeze(0), chosen


# ------------------------ WCSAC's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N')
VAR_MIN, VAR_MAX = 1e-8, 1e8  # WCSAC's bounds on the variance of the discounted cost
STATS = ["qf_loss", "qf_value", "actor_loss", "alpha_loss", "qc_loss", "cvar"]  # wcsac_update's, in progress.csv
EVALS = ["return_mean", "return_std", "cost_mean", "cost_std", "discounted_cost", "critic_qc", "critic_cvar"]


def cvar_weight(risk_level):
    """pdf(Phi^-1(alpha_risk)) / alpha_risk of Eq. 1: CVaR = Q_c + weight * sqrt(V_c). 0 at alpha_risk = 1."""
    normal = torch.distributions.Normal(torch.tensor(0.0, dtype=torch.float64), 1.0)
    return float(normal.log_prob(normal.icdf(torch.tensor(risk_level, dtype=torch.float64))).exp() / risk_level)


def cost_budget(cost_limit, gamma, episode_length):
    """WCSAC's per-step budget d (from Safety Starter Agents' SAC-Lagrangian): limit (1 - gamma^T) / (1 - gamma) / T."""
    return cost_limit * (episode_length if gamma == 1 else (1 - gamma ** episode_length) / (1 - gamma)) / episode_length


def cost_targets(cost, next_qc, next_vc, qc, gamma, not_done):
    """WCSAC's TD targets of C = c + gamma C': mean c + gamma Q_c', variance E[C^2] - Q_c^2 = c^2 + 2 gamma c Q_c' +
    gamma^2 (V_c' + Q_c'^2) - Q_c^2, clamped. Both masked at termination (C' = 0); WCSAC's code masks only the mean."""
    next_qc, next_vc = not_done * next_qc, not_done * next_vc
    var = cost.pow(2) + 2 * gamma * cost * next_qc + gamma ** 2 * next_vc + gamma ** 2 * next_qc.pow(2) - qc.pow(2)
    return cost + gamma * next_qc, var.clamp(VAR_MIN, VAR_MAX)


def gaussian_w2(mean, var, target_mean, target_var):
    """Squared 2-Wasserstein distance of N(m, v), N(m', v'): (m - m')^2 + (sqrt v - sqrt v')^2 (WCSAC's: half of it)."""
    return (mean - target_mean).pow(2) + (var.sqrt() - target_var.sqrt()).pow(2)


def critic_loss(ens, batch, gamma):
    """Twin reward critics as in rde_sac.py and the safety critic's W2 loss, on one next action a'."""
    obs, action, reward, cost, next_obs, terminated = batch
    with torch.no_grad():
        next_action, next_log_prob, _ = ens.act(next_obs)
        next_q = ens.q(next_obs, next_action, target=True).min(dim=1).values  # [N, B]
        # Bootstrap through time-limit truncation: only true termination stops the return.
        target = reward + gamma * (1 - terminated) * (next_q - ens.log_alpha.exp().unsqueeze(-1) * next_log_prob)
        next_qc, next_vc = ens.qc(next_obs, next_action, target=True)
    q, (qc, vc) = ens.q(obs, action), ens.qc(obs, action)  # [N, 2, B]; [N, B] each
    qc_loss = gaussian_w2(qc, vc, *cost_targets(cost, next_qc, next_vc, qc.detach(), gamma, 1 - terminated)).mean(-1)
    cvar = (qc + ens.cvar_weight * vc.sqrt()).detach()  # [N, B]: CVaR of the buffer's (s, a)
    return (q - target.unsqueeze(1)).pow(2).mean(dim=-1).sum(dim=-1), q.mean(dim=(1, 2)), qc_loss, cvar


def actor_alpha_loss(ens, obs, target_entropy, damp=0.0):
    """WCSAC's actor: max Q + entropy - (lambda - damp) CVaR(s, pi(s)), damp [N] its code's damping (weaker while the
    buffer's CVaR is under budget, stronger over); SAC's temperature. --cost-control clip, ensemble: penalty >= 0."""
    action, log_prob, _ = ens.act(obs)
    ens.critic.requires_grad_(False)  # the actor loss trains the actor only
    ens.safety.requires_grad_(False)
    q = ens.q(obs, action).min(dim=1).values  # [N, B]
    cvar = ens.cvar(obs, action) if ens.cost_control != "ensemble" else torch.stack(  # [N, B]; max_k CVaR_k(s, a_j)
        [ens.cvar(obs, action.roll(j, 0)).roll(-j, 0) for j in range(ens.num_members)]).max(dim=0).values
    ens.critic.requires_grad_(True)
    ens.safety.requires_grad_(True)
    alpha, penalty = ens.log_alpha.exp().detach().unsqueeze(-1), ens.multiplier().detach() - damp
    penalty = penalty if ens.cost_control == "wcsac" else penalty.clamp(min=0)
    return ((alpha * log_prob - q + penalty.unsqueeze(-1) * cvar).mean(dim=-1),  # the actor's loss, the temperature's
            -(ens.log_alpha.unsqueeze(-1) * (log_prob.detach() + target_entropy)).mean(dim=-1))


def lambda_loss(ens, cvar, budget):
    """WCSAC's multiplier loss lambda * (d - CVaR(s, a)) on the buffer's (s, a): lambda rises while CVaR exceeds d."""
    return (ens.multiplier().unsqueeze(-1) * (budget - cvar)).mean(dim=-1)


def optimize(loss, *optimizers):  # one backward pass of the members' summed losses, then each optimizer's step
    for opt in optimizers:
        opt.zero_grad()
    loss.backward()
    for opt in optimizers:
        opt.step()


def multiplier_step(ens, optimizer, cvar, budget):
    """One Adam step of the multipliers on lambda_loss, through softplus as in WCSAC's code (docs/departures.md)."""
    optimize(lambda_loss(ens, cvar, budget).sum(), optimizer)


def pid_step(pid, episode_cost, cost_limit, gains):
    """--cost-control pid (Stooke, Achiam, Abbeel, ICML 2020, Alg. 2) on an episode's real cost J_c, e = J_c - limit:
    I <- max(0, I + e), lambda <- max(0, K_p e + K_i I + K_d max(0, J_c - J_c')), in pid [3, N] = (I, J_c', lambda)."""
    kp, ki, kd = gains
    pid[0] = (pid[0] + episode_cost - cost_limit).clamp(min=0)
    pid[2] = (kp * (episode_cost - cost_limit) + ki * pid[0] + kd * (episode_cost - pid[1]).clamp(min=0)).clamp(min=0)
    pid[1] = episode_cost


def wcsac_update(ens, optimizers, batch, gamma, tau, target_entropy, budget, damping=0.0):
    """One gradient step of every member: losses [N], shapes [N, B] (never [B, B]); STATS [6, N], with no host sync."""
    qf_loss, qf_value, qc_loss, cvar = critic_loss(ens, batch, gamma)
    if ens.cost_control == "ensemble":  # the members' largest CVaR of each of the buffer's (s, a)
        cvar = cvar.max(dim=0, keepdim=True).values.expand_as(cvar)
    optimize(qf_loss.sum() + qc_loss.sum(), optimizers["critic"], optimizers["safety"])
    damp = damping * (budget - cvar).mean(dim=-1) if ens.cost_control != "pid" else 0.0  # [N]: WCSAC's damp_s term
    actor_loss, alpha_loss = actor_alpha_loss(ens, batch[0], target_entropy, damp)
    optimize(actor_loss.sum() + alpha_loss.sum(), optimizers["actor"], optimizers["alpha"])
    if ens.cost_control != "pid":  # on the CVaR before the critic step: WCSAC's one graph
        multiplier_step(ens, optimizers["lambda"], cvar, budget)
    ens.update_targets(tau)  # target update period 1 (Table 9)
    return torch.stack([qf_loss, qf_value, actor_loss, alpha_loss, qc_loss, cvar.mean(dim=-1)]).detach()


@torch.no_grad()
def evaluate(ens, env, episodes, beta, kappa, gamma, num_resets, device, seed, global_step):
    """The composite agent with mean actions chosen with p_safe, drawn from its own generator seeded by (seed, step):
    evaluating never changes the run. The row also has the discounted cost met and the critics' view of it (ours)."""
    generator = torch.Generator(device).manual_seed(episode_seed(seed, 1, global_step))
    rows = []  # per episode: return, cost, discounted cost, the critics' Q_c and CVaR at its first (s, a)
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 1, global_step, i))
        done, ret, cost, discounted, t, first = False, 0.0, 0.0, 0.0, 0, None
        while not done:
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
            action, _ = composite_action(ens, obs_t, beta, kappa, num_resets, deterministic=True, generator=generator)
            first = first or (obs_t[None], action[None])  # the episode's first (s, a): the critics' view of it, below
            obs, reward, terminated, truncated, info = env.step(action.cpu().numpy())
            c = float(info.get("cost", 0.0))
            ret, cost, discounted = ret + float(reward), cost + c, discounted + gamma ** t * c
            t, done = t + 1, terminated or truncated
        rows.append((ret, cost, discounted, ens.qc(*first)[0].mean().item(), ens.cvar(*first).mean().item()))
    ret, cost, *rest = zip(*rows)  # rest: the discounted cost met and the critics' Q_c and CVaR, of which only means
    return dict(zip(EVALS, map(float, [np.mean(ret), np.std(ret), np.mean(cost), np.std(cost), *map(np.mean, rest)])))


# ------------------- Algorithm 1; the edges it calls (arguments, environments, run folder, logs, checkpoints) follow it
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
                   args.alpha_init, args.lambda_init, args.risk_level, args.cost_control).to(device)
    optimizers = make_optimizers(ens, args.lr, args.lambda_lr)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    # Everything the loop carries from step to step, in one place: a checkpoint saves it whole.
    loop = SimpleNamespace(global_step=0, grad_step=0, num_resets=0, episode=0, ep_return=0.0, ep_length=0,
                           ep_cost=0.0, cumulative_cost=0.0, stats_sum=torch.zeros(len(STATS), N, device=device),
                           stats_count=0, chosen_counts=torch.zeros(N, dtype=torch.long, device=device),
                           checkpointed_at=0, log_bytes={"progress": 0, "evals": 0, "resets": 0})
    if args.resume:  # before anything is written: a checkpoint that cannot be used leaves the folder as it was
        loop = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"), ens, optimizers, rb, loop)
    log = RunLog(args, device, loop, {
        "progress": ["global_step", "grad_step", "episodic_return", "episodic_cost", "cumulative_cost",
                     "episodic_length", "SPS", *STATS, "oldest",
                     *[f"{name}_{k}" for name in ("alpha", "lambda", "p_select") for k in range(N)]],
        "evals": ["global_step", *EVALS], "resets": ["global_step", "grad_step", "member"]},
        STATS, f"{args.method} on {args.env} ({args.env_id}), N={N}, RR={args.replay_ratio}, kappa={args.kappa}, "
               f"budget d={args.cost_budget:.4f}/step, device={device}")
    checkpoint, model = os.path.join(log.run_dir, "checkpoint.pt"), os.path.join(log.run_dir, "model.pt")
    try:
        reset_due(ens, optimizers, loop, args.reset_interval, rr, log)  # a checkpoint comes before its step's resets
        obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
        while loop.global_step < args.total_timesteps:
            t = loop.global_step = loop.global_step + 1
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
                if args.cost_control == "pid":  # every member's lambda from the composite agent's cost
                    pid_step(ens.pid, loop.ep_cost, args.cost_limit, args.pid_gains)
                per_member = {"alpha": ens.log_alpha.detach().exp(), "lambda": ens.multiplier().detach()}
                log.episode(loop, {"episodic_cost": loop.ep_cost, "cumulative_cost": loop.cumulative_cost, **{
                    f"{name}_{k}": v for name, values in per_member.items() for k, v in enumerate(values.tolist())}})
                loop.episode, loop.ep_cost = loop.episode + 1, 0.0
                obs, _ = env.reset(seed=episode_seed(args.seed, 0, loop.episode))
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if t % args.eval_interval == 0 or t == args.total_timesteps:
                start = time.time()
                log.evaluation(loop, evaluate(ens, eval_env, args.eval_episodes, args.beta, args.kappa, args.gamma,
                                              loop.num_resets, device, args.seed, t), time.time() - start)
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


# --------------------------------------------- the edges: arguments, environments, the run folder, logs and checkpoints
def parse_args(argv=None):
    """The command line (--resume: the run's own), checked flag by flag in `arguments`; then the task, T and dim(A)."""
    p, argv = arguments(), sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.resume:
        return resumed(p, args, "rde_wcsac", parse_args)
    args.argv, args.script, args.env_id = argv, "rde_wcsac", resolve_env_id(args.env, p.error)
    try:
        with make_env(args.env_id) as probe:
            space, spec = probe.action_space, probe.spec
    except Exception as e:  # e.g. an optional dependency of that environment is missing
        p.error(f"cannot make {args.env}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    if not isinstance(space, gym.spaces.Box):
        p.error(f"{args.env} has no continuous action space; SAC needs one")
    args.episode_length = (spec.max_episode_steps if spec else None) or 1000  # T of cost_budget: the time limit
    args.cost_budget = cost_budget(args.cost_limit, args.gamma, args.episode_length)
    args.target_entropy = args.entropy_constraint * space.shape[0]  # Table 9's -1 per action dimension, as WCSAC's
    args.lambda_lr = 50 * args.lr if args.lambda_lr is None else args.lambda_lr  # WCSAC's command line: lr_s 50
    args.method = method_name("WCSAC", args.num_members, args.reset_interval)
    return args


# The paper's tasks are Safety Gym's (Sec. 5), on the safety stack; built in, speed-limit tasks. Costs: info["cost"].
COST_CONTROLS = ["wcsac", "clip", "ensemble", "pid"]  # --cost-control
PAPER_TASKS = ["SafetyPointGoal1-v0", "SafetyPointButton1-v0", "SafetyCarGoal1-v0"]  # Fig. 6 (a)-(c)
# Safety-Gymnasium 1.0.0's ids, loosely: navigation (robot, task, level) and velocity tasks, for the stack without it.
SAFETY_GYMNASIUM_ID = re.compile(r"Safety\w+([0-2](Vision|Debug)?-v0|Velocity-v[01])")
SPEED_LIMIT_TASKS = {  # name: (gymnasium task, speed threshold of Safety-Gymnasium's v1 velocity task, the speed)
    "HalfCheetahSpeedLimit": ("HalfCheetah", 3.2096, "forward"), "HopperSpeedLimit": ("Hopper", 0.7402, "forward"),
    "Walker2dSpeedLimit": ("Walker2d", 2.3415, "forward"), "AntSpeedLimit": ("Ant", 2.6222, "planar"),
    "PendulumSpeedLimit": ("Pendulum", 4.0, "angular")}  # Pendulum: ours, a quick test task


class VelocityCost(gym.Wrapper, gym.utils.RecordConstructorArgs):  # the second: what check_env recreates it from
    """A speed-limit task's cost: 1.0 in a step faster than the threshold, else 0.0. The speed: forward velocity
    (backwards is free, as in Safety-Gymnasium), Ant's planar speed, Pendulum's |theta_dot| (its obs[2])."""
    def __init__(self, env, threshold, kind):
        gym.utils.RecordConstructorArgs.__init__(self, threshold=threshold, kind=kind)
        super().__init__(env)
        self.threshold, self.kind = threshold, kind

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        speed = {"forward": lambda: info["x_velocity"], "angular": lambda: abs(float(obs[2])),
                 "planar": lambda: math.hypot(info["x_velocity"], info["y_velocity"])}[self.kind]()
        return obs, reward, terminated, truncated, {**info, "cost": float(speed > self.threshold)}


class SafetyGymnasiumStep(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """safety_gymnasium.make's 6-value step (gym.make's checker rejects it) as gymnasium's five, the cost in info."""
    def step(self, action):
        obs, reward, cost, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(cost)}


def resolve_env_id(name, error):
    """What make_env takes: a speed-limit task, 'safety_gymnasium:<id>' or a gymnasium id; else one line (`error`)."""
    try:
        from safety_gymnasium.utils.registration import safe_registry  # importing safety_gymnasium registers its tasks
    except ImportError:
        safe_registry = {}  # the main stack: none of its tasks
    if name in SPEED_LIMIT_TASKS or (name in gym.registry and not name.startswith("Safety")):
        return name
    if name in safe_registry:
        return "safety_gymnasium:" + name
    if not safe_registry and SAFETY_GYMNASIUM_ID.fullmatch(name):
        error(f"{name} is a Safety-Gymnasium task, which needs the safety stack (Python 3.10): bash setup_safety.sh, "
              f"then run with .venv-safety/bin/python; built in here: {', '.join(SPEED_LIMIT_TASKS)}")
    known = [*SPEED_LIMIT_TASKS, *PAPER_TASKS, *safe_registry, *(i for i in gym.registry if not i.startswith("Safety"))]
    error(f"unknown environment '{name}'{did_you_mean(name, known)}; a Safety-Gymnasium id (the paper's: "
          f"{', '.join(PAPER_TASKS)}), a built-in speed-limit task ({', '.join(SPEED_LIMIT_TASKS)}) or a "
          f"gymnasium id with continuous actions")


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


def episode_seed(*keys):  # from (run seed, 0 training / 1 evaluation, index...): a resumed run meets the same episodes
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


def save_checkpoint(path, ens, optimizers, rb, loop):
    """The whole run state, written to a temporary file and renamed: the previous one stays whole until this is."""
    state = {"script": "rde_wcsac", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()}, "loop": vars(loop),
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # a copy of the filled rows: a slice would be saved with the whole capacity behind it
             "buffer": {"data": rb.data[:rb.size].to("cpu", copy=True), "pos": rb.pos}}
    save_atomic(path, state)


def load_checkpoint(path, ens, optimizers, rb, fresh):
    """Restore a checkpoint into freshly built objects; returns the loop state, or exits with one line."""
    state = read_checkpoint(path, "rde_wcsac", ens.num_members)
    if set(state.get("loop") or {}) != set(vars(fresh)):  # the loop state `fresh` is what this version's main carries
        usage_error(f"{path} was written by another version of rde_wcsac.py (its loop state differs); resume with that")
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
