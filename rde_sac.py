"""RDE+SAC: Reset with Deep Ensemble agents on top of SAC, for the DeepMind Control Suite.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep
Ensemble Agents", NeurIPS 2023. N SAC agents share one replay buffer, are reset one at a time
(Sec. 3.1) and are composed into the single agent that acts by a softmax over the action values
of the member reset longest ago (Sec. 3.2, Eq. 2). Algorithm 1 is the training loop in `main`.

    python rde_sac.py --env humanoid-run --replay-ratio 4                      # RDE+SAC (N=2)
    python rde_sac.py --env humanoid-run --replay-ratio 4 --num-members 1      # SR+SAC
    python rde_sac.py --env humanoid-run --num-members 1 --reset-interval 0    # SAC
"""
import argparse
import csv
import difflib
import json
import logging
import math
import os
import random
import sys
import time
from fractions import Fraction

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

os.environ.setdefault("MUJOCO_GL", "disable")  # nothing is rendered; avoids GLFW's display warning


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit status 2 (argparse's)
        self.exit(2, f"{self.prog}: error: {message}\n")


def usage_error(message):
    """Bad input found after parsing (a run folder, a checkpoint): one line and exit status 2, as argparse's."""
    Parser(prog=os.path.basename(__file__)).error(message)


def integer(text):
    """argparse type of a count, written 1000000, 1_000_000 or 1e6 (as the paper's tables write it)."""
    try:
        return int(text)
    except ValueError:
        pass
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


def parse_args(argv=None):
    p = Parser(prog="rde_sac.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("experiment")
    g.add_argument("--env", "--env-id", dest="env", default="humanoid-run",
                   help="DMC task as the paper names it (domain-task, Table 5) or a gymnasium id (Pendulum-v1)")
    g.add_argument("--exp-name", default="rde_sac", help="name used in the default run folder")
    g.add_argument("--seed", type=integer, default=1, help="seed of python, numpy, torch and the environment")
    g.add_argument("--cuda", action=argparse.BooleanOptionalAction, default=True, help="use CUDA if available")
    g.add_argument("--torch-deterministic", action=argparse.BooleanOptionalAction, default=True,
                   help="set torch.backends.cudnn.deterministic")
    g.add_argument("--total-timesteps", type=integer, default=1_000_000, help="environment steps (Table 4)")
    g = p.add_argument_group("SAC (defaults: Table 4)")
    g.add_argument("--learning-starts", type=integer, default=5000, help="initial steps of uniform random actions")
    g.add_argument("--batch-size", type=integer, default=1024, help="minibatch size")
    g.add_argument("--buffer-size", type=integer, default=1_000_000, help="replay buffer capacity")
    g.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    g.add_argument("--tau", type=float, default=0.005, help="target smoothing, applied every gradient step")
    g.add_argument("--lr", type=float, default=None, help="Adam learning rate; None: 1e-4 for humanoid-run, else 3e-4")
    g.add_argument("--hidden-size", type=integer, default=1024, help="units of each of the 2 hidden layers")
    g.add_argument("--alpha-init", type=float, default=1.0, help="initial entropy temperature")
    g = p.add_argument_group("RDE (defaults: Table 4)")
    g.add_argument("--num-members", type=integer, default=2, help="ensemble size N (1 = SAC or SR+SAC)")
    g.add_argument("--replay-ratio", type=ratio, default=1.0,
                   help="gradient steps per environment step, e.g. 4, 0.5 or 1/3")
    g.add_argument("--reset-interval", type=integer, default=400_000,
                   help="T_reset in gradient steps of one member; resets are T_reset/(N*RR) env steps apart; 0 = never")
    g.add_argument("--beta", type=float, default=50.0, help="action-select coefficient of Eq. 2")
    g = p.add_argument_group("evaluation and logging")
    g.add_argument("--eval-interval", type=integer, default=10_000, help="environment steps between evaluations")
    g.add_argument("--eval-episodes", type=integer, default=5, help="episodes per evaluation")
    g.add_argument("--log-dir", default=None, help="run folder; None: runs/<env>__<exp-name>__<seed>__<time>")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the logs of another run in --log-dir (without it such a folder is refused)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=False,
                   help="also write TensorBoard scalars (needs: pip install tensorboard)")
    g.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar")
    g.add_argument("--save-model", action=argparse.BooleanOptionalAction, default=False,
                   help="write the final weights to <log-dir>/model.pt")
    g = p.add_argument_group("checkpoints")
    g.add_argument("--checkpoint-interval", type=integer, default=100_000,
                   help="env steps between checkpoints, each written at the next episode end; 0 = none")
    g.add_argument("--checkpoint-buffer", choices=["yes", "no"], default="yes",
                   help="keep the replay buffer in checkpoints ('no': a resumed run refills an empty buffer, "
                        "which changes the algorithm)")
    g.add_argument("--resume", metavar="RUN_DIR", default=None,
                   help="continue the run in RUN_DIR from its checkpoint with its config.json (only --cuda and "
                        "--progress-bar may differ)")
    args = p.parse_args(argv)
    if args.resume:
        try:
            with open(os.path.join(args.resume, "config.json")) as f:
                config = json.load(f)
        except (OSError, ValueError) as e:
            p.error(f"--resume {args.resume}: cannot read its config.json ({type(e).__name__})")
        if config.get("script") != "rde_sac":
            p.error(f"--resume {args.resume}: not a run of rde_sac.py")
        config.pop("device", None)
        # flags newer than the run take their defaults
        args = argparse.Namespace(**{**vars(p.parse_args([])), **config, "resume": args.resume, "cuda": args.cuda,
                                     "progress_bar": args.progress_bar})

    positive = ["total_timesteps", "batch_size", "buffer_size", "hidden_size", "num_members", "eval_interval",
                "eval_episodes"]
    for name in positive:
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.replay_ratio > 0:
        p.error(f"--replay-ratio must be > 0, got {args.replay_ratio}")
    if args.reset_interval < 0 or args.learning_starts < 0 or args.checkpoint_interval < 0:
        p.error("--reset-interval, --learning-starts and --checkpoint-interval must be >= 0")
    if not (0 <= args.gamma <= 1 and 0 < args.tau <= 1 and args.alpha_init > 0):
        p.error("need 0 <= --gamma <= 1, 0 < --tau <= 1 and --alpha-init > 0")
    args.env_id = resolve_env_id(args.env, p.error)
    if args.lr is None:
        args.lr = 1e-4 if args.env_id == "dm_control/humanoid-run-v0" else 3e-4  # Table 4, on the resolved task
    if not args.lr > 0:
        p.error(f"--lr must be > 0, got {args.lr}")
    args.script = "rde_sac"
    args.method = method_name("SAC", args.num_members, args.reset_interval)
    if args.tensorboard:
        try:
            import torch.utils.tensorboard  # noqa: F401
        except ImportError:
            p.error("--tensorboard needs the tensorboard package: pip install tensorboard")
    return args


def method_name(base, num_members, reset_interval):
    """Sec. 4.1's methods as flag settings: X (one member, no resets), SR+X (one member, resets), RDE+X
    (N members, resets); N members without resets is the ablation of Sec. 4.3, 'RDE+X (no reset)'."""
    if num_members == 1:
        return f"SR+{base}" if reset_interval > 0 else base
    return f"RDE+{base}" if reset_interval > 0 else f"RDE+{base} (no reset)"


# ---------------------------------------------------------------------------------------------
# Environments: DMC tasks by the paper's names (Table 5) through shimmy, or any gymnasium id.
# ---------------------------------------------------------------------------------------------
def dmc_task_names():
    """'domain-task' names of every DMC suite task, e.g. 'finger-turn_hard'."""
    import gymnasium as gym
    import shimmy  # noqa: F401  (registers dm_control/<domain>-<task>-v0)
    return sorted(i[len("dm_control/"):-len("-v0")] for i in gym.registry
                  if i.startswith("dm_control/") and i != "dm_control/compatibility-env-v0")


def resolve_env_id(name, error):
    import gymnasium as gym
    try:
        dmc = dmc_task_names()
    except ImportError:
        dmc = []
        if "-" in name and name not in gym.registry:
            error("DMC tasks need dm-control and shimmy: pip install -r requirements.txt")
    if name in dmc:
        return f"dm_control/{name}-v0"
    if name in gym.registry:
        try:
            probe = gym.make(name)
        except Exception as e:  # e.g. an optional dependency of that environment is missing
            error(f"cannot make {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
        space = probe.action_space
        probe.close()
        if not isinstance(space, gym.spaces.Box):
            error(f"{name} has no continuous action space; SAC needs one")
        return name
    error(f"unknown environment '{name}'{did_you_mean(name, [*dmc, *gym.registry])}; the DMC tasks of Table 5 "
          f"(e.g. cheetah-run, finger-turn_hard), any other DMC domain-task, or a gymnasium id with continuous "
          f"actions, e.g. Pendulum-v1")


def did_you_mean(name, candidates):
    """' (did you mean A, B?)' with the closest of the candidates, or '' when none is close."""
    close = difflib.get_close_matches(name, list(dict.fromkeys(candidates)), n=3, cutoff=0.75)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def make_env(env_id):
    import gymnasium as gym
    if env_id.startswith("dm_control/"):
        import shimmy  # noqa: F401
        logging.getLogger("absl").setLevel(logging.ERROR)  # MuJoCo's model-compiler deprecation notices
    env = gym.make(env_id)
    return gym.wrappers.FlattenObservation(env)  # DMC observations are dicts


def episode_seed(*keys):
    """The environment seed of one episode, from (run seed, 0 = training / 1 = evaluation, index...):
    every episode is seeded, so a resumed run meets the same episodes as an uninterrupted one."""
    return int(np.random.SeedSequence(keys).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------
# Networks, batched over the ensemble: weights [N, (2,) in, out], one matmul per layer for all
# members. Every member's parameters are drawn by `init_member`, so a reset re-draws one slice.
# ---------------------------------------------------------------------------------------------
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
        if member is None:
            return x @ self.weight + self.bias
        return x @ self.weight[member] + self.bias[member]


def mlp(ens_shape, sizes):
    return nn.ModuleList(EnsembleLinear(ens_shape, i, o) for i, o in zip(sizes[:-1], sizes[1:]))


def forward_mlp(layers, x, member=None):
    *hidden, output = layers  # a list (slicing a ModuleList builds a new one, each call)
    for layer in hidden:
        x = F.relu(layer(x, member))
    return output(x, member)


LOG_STD_MIN, LOG_STD_MAX = -5, 2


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
        """obs [B, obs] -> sampled actions [N, B, A], their log-probs [N, B], mean actions [N, B, A].
        The noise comes from `generator` (default: torch's global one)."""
        mean, log_std = forward_mlp(self.actor, obs).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        x = mean + log_std.exp() * noise
        y = torch.tanh(x)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)).sum(-1)  # tanh change of variables
        return y * self.action_scale + self.action_bias, log_prob, torch.tanh(mean) * self.action_scale + self.action_bias

    def q(self, obs, action, target=False, member=None):
        """Twin Q-values [N, 2, B] of obs [B, obs] and actions [B, A] or [N, B, A] (one per member).
        With `member`, only that member's critic scores actions [B, A]: result [2, B]."""
        x = torch.cat([obs.expand(*action.shape[:-1], obs.shape[-1]), action], dim=-1)
        if x.dim() == 3:
            x = x.unsqueeze(1)  # [N, 1, B, in]: both twins see the member's own actions
        return forward_mlp(self.critic_target if target else self.critic, x, member).squeeze(-1)

    @torch.no_grad()
    def update_targets(self, tau):
        for target, source in zip(self.critic_target.parameters(), self.critic.parameters()):
            target.lerp_(source, tau)


class EnsembleAdam(torch.optim.Optimizer):
    """Adam (as torch.optim.Adam) over parameters whose dim 0 is the member, with a bias-correction step
    count per member of every parameter, so that `reset_member` can make one member's state (in all or
    some parameters) a fresh Adam's. One pass of torch._foreach_* ops updates all parameters; the bias
    corrections of all parameters and members are computed together, once per step."""

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-8):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps))

    @torch.no_grad()
    def step(self):
        for group in self.param_groups:
            (beta1, beta2), lr, eps = group["betas"], group["lr"], group["eps"]
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            for p in params:
                if not self.state[p]:
                    self.state[p].update(step=torch.zeros(p.shape[0], dtype=torch.float64, device=p.device),
                                         exp_avg=torch.zeros_like(p), exp_avg_sq=torch.zeros_like(p))
            states = [self.state[p] for p in params]
            grads, steps = [p.grad for p in params], [s["step"] for s in states]
            exp_avg, exp_avg_sq = [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states]
            torch._foreach_add_(steps, 1)
            step = torch.stack(steps)  # [params, N], float64: exact counts, as torch's Python floats
            step_size = (-lr / (1 - beta1 ** step)).to(params[0].dtype)
            bias2_sqrt = (1 - beta2 ** step).sqrt_().to(params[0].dtype)
            per_member = [(-1,) + (1,) * (p.dim() - 1) for p in params]
            torch._foreach_lerp_(exp_avg, grads, 1 - beta1)
            torch._foreach_mul_(exp_avg_sq, beta2)
            torch._foreach_addcmul_(exp_avg_sq, grads, grads, value=1 - beta2)
            # p += step_size * m / (sqrt(v) / sqrt(1 - beta2^t) + eps), step_size = -lr / (1 - beta1^t)
            denom = torch._foreach_sqrt(exp_avg_sq)
            torch._foreach_div_(denom, [b.view(shape) for b, shape in zip(bias2_sqrt, per_member)])
            torch._foreach_add_(denom, eps)
            torch._foreach_div_(denom, [s.view(shape) for s, shape in zip(step_size, per_member)])
            torch._foreach_addcdiv_(params, exp_avg, denom)

    # torch wraps an optimizer's step() for its profiler and step hooks, which cost about 0.1 ms a call on a CPU (a
    # third of a small network's whole step); we use neither, and mark the step as wrapped so that it stays bare.
    step.hooked = True

    @torch.no_grad()
    def reset_member(self, k, params=None):
        """Member k's state in `params` (default: all) becomes a fresh Adam's: moments and step count 0."""
        for p in self.state if params is None else params:
            for value in self.state[p].values():
                value[k] = 0

    def load_state_dict(self, state_dict):
        """torch's, then every state tensor onto its parameter's device: torch leaves 'step' where it was
        loaded (a checkpoint is loaded on the CPU), and a CUDA run's next step would mix devices."""
        super().load_state_dict(state_dict)
        for p, state in self.state.items():
            for key, value in state.items():
                state[key] = value.to(p.device)


def make_optimizers(ens, lr):
    return {"actor": EnsembleAdam(ens.actor.parameters(), lr), "critic": EnsembleAdam(ens.critic.parameters(), lr),
            "alpha": EnsembleAdam([ens.log_alpha], lr)}


# ---------------------------------------------------------------------------------------------
# Replay buffer: one row per transition (obs, action, reward, next_obs, terminated), kept on the
# training device, so that sampling a minibatch costs no host-device copy.
# ---------------------------------------------------------------------------------------------
class ReplayBuffer:
    def __init__(self, capacity, obs_dim, act_dim, device):
        self.split = [obs_dim, act_dim, 1, obs_dim, 1]
        self.data = torch.zeros(capacity, sum(self.split), device=device)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs, action, reward, next_obs, terminated):
        row = np.concatenate([obs, action, [reward], next_obs, [float(terminated)]]).astype(np.float32)
        self.data[self.pos] = torch.from_numpy(row)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size):
        idx = torch.randint(0, self.size, (batch_size,), device=self.data.device)
        obs, action, reward, next_obs, terminated = self.data[idx].split(self.split, dim=-1)
        return obs, action, reward.squeeze(-1), next_obs, terminated.squeeze(-1)


# ---------------------------------------------------------------------------------------------
# RDE: the schedule of Alg. 1, the selection of Eq. 2 and the reset of one member (Sec. 3).
# Pure functions of their arguments; rde_dqn.py and rde_wcsac.py carry the same copies.
# ---------------------------------------------------------------------------------------------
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


def reset_member(ens, optimizers, k):
    """Alg. 1, 'Reset theta_k': member k becomes as freshly built, networks, targets, temperature and
    optimizer state (Adam's moments and step count) included; no other member changes."""
    ens.init_member(k)
    for opt in optimizers.values():
        opt.reset_member(k)


@torch.no_grad()
def composite_action(ens, obs, beta, num_resets, deterministic=False, generator=None):
    """Alg. 1: every member proposes a_t^i; the oldest member's critic scores each proposal (min of
    its twins); one is sampled with p_select (Eq. 2), uniform before the first reset. Returns the
    action [A] and the chosen member [1], both on the device."""
    sampled, _, mean = ens.act(obs.unsqueeze(0), generator)
    proposals = (mean if deterministic else sampled).squeeze(1)  # [N, A]
    if num_resets == 0:
        p_select = torch.full((ens.num_members,), 1 / ens.num_members, device=obs.device)
    else:
        q = ens.q(obs, proposals, member=oldest_member(num_resets, ens.num_members)).min(dim=0).values
        p_select = selection_probs(q, beta)
    chosen = torch.multinomial(p_select, 1, generator=generator)
    return proposals[chosen].squeeze(0), chosen


# ---------------------------------------------------------------------------------------------
# SAC's update for all members at once, on one shared minibatch (Alg. 1, 'Update theta_1..N').
# Every loss is [N] (one per member); shapes are [N, B] throughout, never [B, B].
# ---------------------------------------------------------------------------------------------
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


def sac_update(ens, optimizers, batch, gamma, tau, target_entropy):
    """One gradient step of every member. Returns detached per-member stats (no host sync)."""
    qf_loss, qf_value = critic_loss(ens, batch, gamma)
    optimizers["critic"].zero_grad(set_to_none=True)
    qf_loss.sum().backward()
    optimizers["critic"].step()
    actor_loss, alpha_loss = actor_alpha_loss(ens, batch[0], target_entropy)
    optimizers["actor"].zero_grad(set_to_none=True)
    optimizers["alpha"].zero_grad(set_to_none=True)
    (actor_loss.sum() + alpha_loss.sum()).backward()
    optimizers["actor"].step()
    optimizers["alpha"].step()
    ens.update_targets(tau)  # target update period 1 (Table 4)
    return torch.stack([qf_loss, qf_value, actor_loss, alpha_loss]).detach()


@torch.no_grad()
def evaluate(ens, env, episodes, beta, num_resets, device, seed, global_step):
    """The composite agent with mean actions, proposals sampled from p_select as in training. Its random
    draws come from a generator of its own, seeded by (seed, step), so that how often and how long one
    evaluates never changes the training run."""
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
    return float(np.mean(returns)), float(np.std(returns))


# ---------------------------------------------------------------------------------------------
# Logging and checkpoints. CSV rows are flushed as written; a checkpoint is written to a temporary
# file and renamed, so an interrupted run keeps its logs and its last complete checkpoint.
# ---------------------------------------------------------------------------------------------
class CSVLog:
    """A CSV file written row by row. With `keep`, an existing file is cut to its first `keep` rows
    (those before the checkpoint a run resumes from) and continued."""

    def __init__(self, path, fields, keep=None):
        if keep is not None:
            with open(path, newline="") as f:
                lines = f.readlines()[:keep + 1]
            with open(path, "w", newline="") as f:
                f.writelines(lines)
        self.file = open(path, "a" if keep is not None else "w", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)
        self.rows = keep or 0
        if keep is None:
            self.writer.writeheader()
            self.file.flush()

    def write(self, row):
        self.writer.writerow(row)
        self.file.flush()
        self.rows += 1


def save_checkpoint(path, ens, optimizers, rb, loop, with_buffer):
    state = {"script": "rde_sac", "num_members": ens.num_members, "ensemble": ens.state_dict(),
             "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()}, "loop": loop,
             "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
             # a copy of the filled rows: a slice would be saved with the whole capacity behind it
             "buffer": {"data": rb.data[:rb.size].to("cpu", copy=True), "pos": rb.pos} if with_buffer else None}
    with open(path + ".tmp", "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)  # atomic: the previous checkpoint stays whole until this one is


def load_checkpoint(path, ens, optimizers, rb, checkpoint_interval):
    """Restore a checkpoint into freshly built objects; returns the loop state. Exits with one line
    if the file is missing, truncated, corrupt, or from another script or ensemble size."""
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
    if not isinstance(state, dict) or state.get("script") != "rde_sac":
        usage_error(f"{path} was not written by rde_sac.py")
    if state["num_members"] != ens.num_members:
        usage_error(f"{path} holds {state['num_members']} members, the run's config {ens.num_members}")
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
    return state["loop"]


RUN_FILES = ["config.json", "progress.csv", "evals.csv", "resets.csv", "checkpoint.pt", "model.pt"]


def claim_run_dir(run_dir, overwrite):
    """Never lose a run: a folder that holds another run's logs is refused (one line), unless --overwrite,
    which removes those logs first. Called before anything is written."""
    found = sorted(f for f in (os.listdir(run_dir) if os.path.isdir(run_dir) else [])
                   if f in RUN_FILES or f.startswith("events.out.tfevents."))
    if found and not overwrite:
        usage_error(f"{run_dir} holds another run's logs ({', '.join(found)}); pass another --log-dir, "
                    f"--resume {run_dir} to continue that run, or --overwrite to replace it")
    for f in found:
        os.remove(os.path.join(run_dir, f))
    os.makedirs(run_dir, exist_ok=True)


def save_model(path, ens, args):
    torch.save({"ensemble": ens.state_dict(), "config": vars(args)}, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: never a half-written model.pt


def speed_note(seconds_per_step, steps_left, device, quick_run):
    """What the rest of the run costs at the rate measured after its first updates. Paper scale on a CPU
    takes weeks (benchmarks/throughput.py times Table 4's gradient step), so there it says what to do."""
    seconds = seconds_per_step * steps_left
    days = int(seconds // 86400)
    eta = (f"{days} days {seconds % 86400 / 3600:.0f} h" if days else f"{seconds / 3600:.1f} h" if seconds >= 3600
           else f"{seconds / 60:.0f} min")
    note = (f"{1 / seconds_per_step:.1f} env steps/s after the first updates: the remaining {steps_left} steps "
            f"take about {eta} on the {device.type.upper()}")
    if device.type == "cpu" and days:
        note += f"; paper scale needs a GPU (--cuda), or a quick CPU run: {quick_run}"
    return note


def reset_due(ens, optimizers, num_resets, global_step, grad_step, replay_ratio, reset_interval, log, write):
    """Alg. 1, 'if t % (T_reset / N) == 0: reset theta_k, k <- (k + 1) % N': every reset due by env step
    `global_step`, each written to resets.csv and printed. Returns the number of resets done."""
    while num_resets < num_resets_due(global_step, reset_interval, ens.num_members, replay_ratio):
        member = oldest_member(num_resets, ens.num_members)  # theta_k: the member reset longest ago
        reset_member(ens, optimizers, member)
        num_resets += 1
        log.write({"global_step": global_step, "grad_step": grad_step, "member": member})
        write(f"step {global_step}: reset member {member}")
    return num_resets


QUICK_RUN = "--hidden-size 256 --batch-size 256 --total-timesteps 100000"  # what a CPU does in hours


def main(argv=None):
    args = parse_args(argv)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    run_dir = args.resume or args.log_dir or os.path.join(
        "runs", f"{args.env.replace('/', '-')}__{args.exp_name}__{args.seed}__{int(time.time())}")
    if not args.resume:
        claim_run_dir(run_dir, args.overwrite)
    checkpoint_path = os.path.join(run_dir, "checkpoint.pt")

    env, eval_env = make_env(args.env_id), make_env(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N, rr = args.num_members, exact_ratio(args.replay_ratio)
    ens = Ensemble(N, obs_dim, act_dim, args.hidden_size, env.action_space.low, env.action_space.high,
                   args.alpha_init).to(device)
    optimizers = make_optimizers(ens, args.lr)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    target_entropy = -float(act_dim)  # SB3's (and the SAC paper's) -dim(A)
    loop = {"global_step": 0, "grad_step": 0, "num_resets": 0, "episode": 0, "stats_sum": torch.zeros(4, N),
            "stats_count": 0, "chosen_counts": torch.zeros(N, dtype=torch.long), "checkpointed_at": 0, "rows": {}}
    if args.resume:
        loop = load_checkpoint(checkpoint_path, ens, optimizers, rb, args.checkpoint_interval)  # before any log
    else:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump({**vars(args), "device": str(device)}, f, indent=2)
    rows = loop["rows"]
    progress = CSVLog(os.path.join(run_dir, "progress.csv"),
                      ["global_step", "grad_step", "episodic_return", "episodic_length", "SPS", "qf_loss",
                       "qf_value", "actor_loss", "alpha_loss", "oldest", *[f"alpha_{k}" for k in range(N)],
                       *[f"p_select_{k}" for k in range(N)]], rows.get("progress"))
    evals = CSVLog(os.path.join(run_dir, "evals.csv"), ["global_step", "return_mean", "return_std"], rows.get("evals"))
    resets = CSVLog(os.path.join(run_dir, "resets.csv"), ["global_step", "grad_step", "member"], rows.get("resets"))
    writer = None
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(run_dir, purge_step=loop["global_step"] + 1 if args.resume else None)
    print(f"{args.method} on {args.env} ({args.env_id}), N={N}, RR={args.replay_ratio}, device={device}; "
          f"{'resuming at step %d in' % loop['global_step'] if args.resume else 'logging to'} {run_dir}",
          file=sys.stderr, flush=True)  # on its own line, before the bar
    from tqdm import tqdm
    bar = tqdm(total=args.total_timesteps, initial=loop["global_step"], disable=not args.progress_bar, unit="step",
               mininterval=1.0)

    grad_step, num_resets, episode = loop["grad_step"], loop["num_resets"], loop["episode"]
    stats_sum, stats_count = loop["stats_sum"].to(device), loop["stats_count"]
    chosen_counts, checkpointed_at = loop["chosen_counts"], loop["checkpointed_at"]
    # A checkpoint holds the agent before the resets of its step (they come after its evaluation): do them now.
    num_resets = reset_due(ens, optimizers, num_resets, loop["global_step"], grad_step, rr, args.reset_interval,
                           resets, bar.write)
    obs, _ = env.reset(seed=episode_seed(args.seed, 0, episode))
    ep_return, ep_length = 0.0, 0
    last_row_time, last_row_step, eval_time, eval_seconds = time.time(), loop["global_step"], 0.0, 0.0
    first_update = None  # (time, env step, eval seconds) at this process's first update, for speed_note
    tb_names = {"episodic_return": "charts/episodic_return", "episodic_length": "charts/episodic_length",
                "SPS": "charts/SPS", "qf_loss": "losses/qf_loss", "qf_value": "losses/qf_values",
                "actor_loss": "losses/actor_loss", "alpha_loss": "losses/alpha_loss"}
    try:
        for global_step in range(loop["global_step"] + 1, args.total_timesteps + 1):
            # Alg. 1: a_t^i ~ pi_i(.|s_t) for every member; sample a_t with p_select (Eq. 2).
            if global_step <= args.learning_starts:
                action = np.random.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            else:
                action_t, chosen = composite_action(ens, torch.as_tensor(obs, dtype=torch.float32, device=device),
                                                    args.beta, num_resets)
                action = torch.cat([action_t, chosen.to(action_t.dtype)]).cpu().numpy()  # the step's one host sync
                action, chosen = action[:-1], int(action[-1])
                chosen_counts[chosen] += 1
            # Alg. 1: execute a_t, store the transition in D.
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rb.add(obs, action, reward, next_obs, terminated)
            obs, ep_return, ep_length = next_obs, ep_return + float(reward), ep_length + 1
            # Alg. 1: for j = 1..RR, sample a minibatch and update theta_1..theta_N on it.
            while grad_step < num_updates_due(global_step, args.learning_starts, rr):
                stats_sum += sac_update(ens, optimizers, rb.sample(args.batch_size), args.gamma, args.tau,
                                        target_entropy)
                stats_count, grad_step = stats_count + 1, grad_step + 1
            if first_update is None and stats_count:
                first_update = (time.time(), global_step, eval_seconds)
            elif first_update and global_step == first_update[1] + 100:
                seconds = time.time() - first_update[0] - (eval_seconds - first_update[2])
                bar.write(speed_note(seconds / 100, args.total_timesteps - global_step, device, QUICK_RUN))
            episode_ended = terminated or truncated
            if episode_ended:
                now = time.time()
                sps = (global_step - last_row_step) / max(now - last_row_time - eval_time, 1e-9)
                alpha = ens.log_alpha.detach().exp().cpu()
                taken = chosen_counts / max(int(chosen_counts.sum()), 1)
                row = {"global_step": global_step, "grad_step": grad_step, "episodic_return": ep_return,
                       "episodic_length": ep_length, "SPS": round(sps, 1), "oldest": oldest_member(num_resets, N),
                       **{f"alpha_{k}": float(alpha[k]) for k in range(N)},
                       **{f"p_select_{k}": float(taken[k]) if chosen_counts.sum() else "" for k in range(N)}}
                if stats_count:
                    stats = (stats_sum / stats_count).mean(dim=1).tolist()
                    row.update(zip(["qf_loss", "qf_value", "actor_loss", "alpha_loss"], stats))
                progress.write(row)
                if writer:
                    for name, tag in tb_names.items():
                        if name in row:
                            writer.add_scalar(tag, row[name], global_step)
                    writer.add_scalar("losses/alpha", float(alpha.mean()), global_step)
                bar.set_postfix(ret=f"{ep_return:.1f}", resets=num_resets, refresh=False)  # the bar's rate is live
                stats_sum.zero_()
                stats_count, eval_time, last_row_time, last_row_step = 0, 0.0, now, global_step
                chosen_counts.zero_()
                episode += 1
                obs, _ = env.reset(seed=episode_seed(args.seed, 0, episode))
                ep_return, ep_length = 0.0, 0
            # Evaluation, checkpoint and final model come before this step's resets: a score taken at a reset
            # step is the trained agent's, not a freshly reset member's (Nikishin et al. evaluate first too).
            if global_step % args.eval_interval == 0 or global_step == args.total_timesteps:
                start = time.time()
                mean, std = evaluate(ens, eval_env, args.eval_episodes, args.beta, num_resets, device, args.seed,
                                     global_step)
                evals.write({"global_step": global_step, "return_mean": mean, "return_std": std})
                if writer:
                    writer.add_scalar("eval/episodic_return", mean, global_step)
                bar.write(f"step {global_step}: eval return {mean:.2f} +- {std:.2f}")
                eval_time += time.time() - start
                eval_seconds += time.time() - start
            # Checkpoints fall on episode ends, so that a resumed run starts where this one would go on.
            if (episode_ended and args.checkpoint_interval
                    and global_step // args.checkpoint_interval > checkpointed_at // args.checkpoint_interval):
                checkpointed_at = global_step
                save_checkpoint(checkpoint_path, ens, optimizers, rb, {
                    "global_step": global_step, "grad_step": grad_step, "num_resets": num_resets, "episode": episode,
                    "stats_sum": stats_sum.cpu(), "stats_count": stats_count, "chosen_counts": chosen_counts,
                    "checkpointed_at": checkpointed_at,
                    "rows": {"progress": progress.rows, "evals": evals.rows, "resets": resets.rows}},
                    args.checkpoint_buffer == "yes")
            if global_step == args.total_timesteps and args.save_model:
                save_model(os.path.join(run_dir, "model.pt"), ens, args)
            # Alg. 1: if t % (T_reset / N) == 0, reset theta_k and k <- (k + 1) % N.
            num_resets = reset_due(ens, optimizers, num_resets, global_step, grad_step, rr, args.reset_interval,
                                   resets, bar.write)
            bar.update(1)
    except KeyboardInterrupt:
        print(f"\ninterrupted; logs so far are in {run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        bar.close()
        if writer:
            writer.close()
    env.close()
    eval_env.close()
    return run_dir


if __name__ == "__main__":
    main()
