"""Plain-torch DQN and SAC loops, the yardstick of benchmarks/throughput*.py: what a careful user writes without an
ensemble (nn.Sequential, torch.optim.Adam, a numpy buffer) for rde_dqn.py's / rde_sac.py's work at N = 1 (the same
networks, losses, batch and schedule; no logs, no evaluation). Each returns env steps/s after learning starts."""
import math
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(sizes):
    layers = [layer for i, o in zip(sizes[:-1], sizes[1:]) for layer in (nn.Linear(i, o), nn.ReLU())]
    return nn.Sequential(*layers[:-1])  # no ReLU after the output layer


def plain_dqn(env_id="CartPole-v1", steps=3000, learning_starts=1000, hidden=64, batch_size=128, lr=2.5e-4,
              gamma=0.99, target_update_interval=500, seed=0, hidden_sizes=None, huber=True, max_grad_norm=10.0):
    """DQN with rde_dqn.py's MLP (4 hidden layers), epsilon-greedy with the same linear schedule; with hidden_sizes=
    (120, 84), huber=False, max_grad_norm=None the work of CleanRL's dqn.py (its MLP, MSE loss, no clipping)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = gym.make(env_id)
    obs_dim, num_actions = env.observation_space.shape[0], int(env.action_space.n)
    sizes = [obs_dim, *(hidden_sizes or [hidden] * 4), num_actions]
    q, q_target = mlp(sizes), mlp(sizes)
    q_target.load_state_dict(q.state_dict())
    optimizer = torch.optim.Adam(q.parameters(), lr=lr)
    capacity = learning_starts + steps
    buf_obs, buf_next = np.zeros((capacity, obs_dim), np.float32), np.zeros((capacity, obs_dim), np.float32)
    buf_action, buf_reward, buf_done = (np.zeros(capacity, dtype) for dtype in (np.int64, np.float32, np.float32))
    obs, _ = env.reset(seed=seed)
    for t in range(1, learning_starts + steps + 1):
        if t == learning_starts + 1:
            start = time.perf_counter()
        epsilon = 1.0 if t <= learning_starts else max(0.05, 1 - 0.95 * t / 10_000)
        if rng.random() < epsilon:
            action = int(rng.integers(num_actions))
        else:
            with torch.no_grad():
                action = int(q(torch.as_tensor(obs)).argmax())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        i = t - 1
        buf_obs[i], buf_action[i], buf_reward[i], buf_next[i], buf_done[i] = obs, action, reward, next_obs, terminated
        obs = env.reset()[0] if terminated or truncated else next_obs
        if t > learning_starts:
            idx = rng.integers(0, t, batch_size)
            b_obs, b_action, b_reward, b_next, b_done = (torch.as_tensor(buf[idx]) for buf in
                                                         (buf_obs, buf_action, buf_reward, buf_next, buf_done))
            with torch.no_grad():
                target = b_reward + gamma * (1 - b_done) * q_target(b_next).max(dim=1).values
            q_taken = q(b_obs).gather(1, b_action.unsqueeze(1)).squeeze(1)
            loss = (F.smooth_l1_loss if huber else F.mse_loss)(q_taken, target)
            optimizer.zero_grad()
            loss.backward()
            if max_grad_norm:
                nn.utils.clip_grad_norm_(q.parameters(), max_grad_norm)
            optimizer.step()
            if t % target_update_interval == 0:
                q_target.load_state_dict(q.state_dict())
    return steps / (time.perf_counter() - start)


def plain_sac(env_id="Pendulum-v1", steps=1000, learning_starts=1000, hidden=256, batch_size=256, lr=3e-4,
              gamma=0.99, tau=0.005, seed=0):
    """SAC as rde_sac.py's at N = 1: tanh-Gaussian actor (log-std in [-5, 2]), twin critics with Polyak targets,
    learned temperature with target entropy -dim(A), every update every step."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    scale, bias = (torch.as_tensor(x, dtype=torch.float32) for x in ((high - low) / 2, (high + low) / 2))
    actor = mlp([obs_dim, hidden, hidden, 2 * act_dim])
    critics = nn.ModuleList(mlp([obs_dim + act_dim, hidden, hidden, 1]) for _ in range(2))
    targets = nn.ModuleList(mlp([obs_dim + act_dim, hidden, hidden, 1]) for _ in range(2))
    targets.load_state_dict(critics.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    actor_opt, critic_opt = torch.optim.Adam(actor.parameters(), lr=lr), torch.optim.Adam(critics.parameters(), lr=lr)
    alpha_opt = torch.optim.Adam([log_alpha], lr=lr)

    def act(o):
        mean, log_std = actor(o).chunk(2, dim=-1)
        log_std = -5 + 3.5 * (torch.tanh(log_std) + 1)
        noise = torch.randn_like(mean)
        y = torch.tanh(mean + log_std.exp() * noise)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(scale * (1 - y.pow(2)) + 1e-6)).sum(-1)
        return y * scale + bias, log_prob

    def q_min(nets, o, a):
        x = torch.cat([o, a], dim=-1)
        return torch.min(nets[0](x), nets[1](x)).squeeze(-1)
    capacity = learning_starts + steps
    buf = np.zeros((capacity, 2 * obs_dim + act_dim + 2), np.float32)
    obs, _ = env.reset(seed=seed)
    for t in range(1, learning_starts + steps + 1):
        if t == learning_starts + 1:
            start = time.perf_counter()
        if t <= learning_starts:
            action = rng.uniform(low, high).astype(np.float32)
        else:
            with torch.no_grad():
                action = act(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].squeeze(0).numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buf[t - 1] = np.concatenate([obs, action, [reward], next_obs, [float(terminated)]])
        obs = env.reset()[0] if terminated or truncated else next_obs
        if t > learning_starts:
            b = torch.as_tensor(buf[rng.integers(0, t, batch_size)])
            b_obs, b_action, b_reward, b_next, b_done = b.split([obs_dim, act_dim, 1, obs_dim, 1], dim=-1)
            with torch.no_grad():
                next_action, next_log_prob = act(b_next)
                alpha = log_alpha.exp()
                target = b_reward.squeeze(-1) + gamma * (1 - b_done.squeeze(-1)) * (
                    q_min(targets, b_next, next_action) - alpha * next_log_prob)
            x = torch.cat([b_obs, b_action], dim=-1)
            critic_loss = sum(F.mse_loss(c(x).squeeze(-1), target) for c in critics)
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
            action_pi, log_prob = act(b_obs)
            critics.requires_grad_(False)
            actor_loss = (log_alpha.exp().detach() * log_prob - q_min(critics, b_obs, action_pi)).mean()
            critics.requires_grad_(True)
            alpha_loss = -(log_alpha * (log_prob.detach() - act_dim)).mean()
            actor_opt.zero_grad()
            alpha_opt.zero_grad()
            (actor_loss + alpha_loss).backward()
            actor_opt.step()
            alpha_opt.step()
            with torch.no_grad():
                for target_p, p in zip(targets.parameters(), critics.parameters()):
                    target_p.lerp_(p, tau)
    return steps / (time.perf_counter() - start)
