"""rde_dqn.py: the batched Q-ensembles, resets with a depth, the composite agent with epsilon, the replay
buffer of single frames, the Atari and MiniGrid pipelines, end-to-end runs and bad input."""
import json
import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn

from conftest import load, read_csv, run_cli, stop_at_the_second_checkpoint

R = load("rde_dqn")
OBS, ACT = 3, 4
ATARI_OBS = (4, 84, 84)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These networks are tiny: on a shared 2-core machine one thread is faster than two contended ones."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny(N, cnn=False, hidden=8, seed=0):
    torch.manual_seed(seed)
    return R.Ensemble(N, ATARI_OBS if cnn else (OBS,), ACT, hidden, cnn=cnn)


def batch(cnn=False, B=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    if cnn:
        obs = torch.randint(0, 256, (2, B, *ATARI_OBS), generator=g, dtype=torch.uint8)
    else:
        obs = torch.randn(2, B, OBS, generator=g)
    return (obs[0], torch.randint(0, ACT, (B,), generator=g), torch.randn(B, generator=g), obs[1],
            (torch.rand(B, generator=g) < 0.2).float())


def make_optimizer(ens, name, lr):  # as main builds it: one over the whole Q-network, its state per member
    return {"adam": R.EnsembleAdam, "rmsprop": R.EnsembleRMSprop}[name](ens.q.parameters(), lr)


def trained(N, cnn=False, optimizer="adam", lr=1e-2):
    ens = tiny(N, cnn)
    opt = make_optimizer(ens, optimizer, lr)
    for i in range(4):
        R.dqn_update(ens, opt, batch(cnn, B=8 if cnn else 16, seed=i), 0.99, 10.0)
        ens.update_targets(0.5)  # targets differ from the online networks, so the copy on reset is visible
    return ens, opt


def layer_tensors(net, k):
    """Member k's tensors of every layer: [{name: tensor}] from the first layer to the output layer."""
    return [{name: p[k].detach().clone() for name, p in layer.named_parameters()} for layer in net.layers]


# ----------------------------------------------------------------------------- resets
@pytest.mark.parametrize("cnn, N, k, depth", [(False, 1, 0, 5), (False, 2, 1, 2), (False, 3, 1, 1), (False, 3, 2, 5),
                                              (True, 2, 0, 2), (True, 2, 1, 1), (True, 2, 1, 5)])
def test_reset_redraws_exactly_the_last_depth_layers_of_member_k_as_a_fresh_build(cnn, N, k, depth):
    """How we know a reset of a batched member is a fresh build: layers are drawn from the output backwards by
    `init_member` alone, so a fresh one-member ensemble built from the same RNG state must equal member k's
    reset layers bit for bit; every other layer, every other member and the other targets keep their values."""
    ens, opt = trained(N, cnn)
    before = [(layer_tensors(ens.q, j), layer_tensors(ens.q_target, j)) for j in range(N)]
    torch.manual_seed(1234)
    R.reset_member(ens, opt, k, depth)
    torch.manual_seed(1234)
    fresh = layer_tensors(R.Ensemble(1, ATARI_OBS if cnn else (OBS,), ACT, 8, cnn=cnn).q, 0)
    online, target = layer_tensors(ens.q, k), layer_tensors(ens.q_target, k)
    reset_layers = range(R.NUM_LAYERS - depth, R.NUM_LAYERS)
    for i in range(R.NUM_LAYERS):
        for name in online[i]:
            if i in reset_layers:
                assert torch.equal(online[i][name], fresh[i][name]), (i, name)
                assert torch.equal(target[i][name], online[i][name]), (i, name)  # its target is a copy
                assert not torch.equal(online[i][name], before[k][0][i][name]), (i, name)  # re-drawn
            else:
                assert torch.equal(online[i][name], before[k][0][i][name]), (i, name)
                assert torch.equal(target[i][name], before[k][1][i][name]), (i, name)
                assert not torch.equal(target[i][name], online[i][name]), (i, name)  # the lagging target stays
    for j in set(range(N)) - {k}:
        for now, then in zip([layer_tensors(ens.q, j), layer_tensors(ens.q_target, j)], before[j]):
            for i in range(R.NUM_LAYERS):
                assert all(torch.equal(now[i][name], then[i][name]) for name in now[i]), (j, i)


def test_other_members_are_untouched_by_a_reset():
    ens, opt = trained(3)
    before = {name: p.detach().clone() for name, p in ens.named_parameters()}
    R.reset_member(ens, opt, 1, 5)
    for name, p in ens.named_parameters():
        assert torch.equal(p[0], before[name][0]) and torch.equal(p[2], before[name][2]), name
        assert not torch.equal(p[1], before[name][1]), name


@pytest.mark.parametrize("optimizer", ["adam", "rmsprop"])
def test_reset_clears_the_optimizer_state_of_the_reset_layers_of_member_k_only(optimizer):
    ens, opt = trained(3, optimizer=optimizer)
    assert opt.params == list(ens.q.parameters())  # one optimizer, one pass
    before = {id(p): {key: v.clone() for key, v in opt.state[p].items()} for p in opt.state}
    R.reset_member(ens, opt, 1, depth=2)
    for i, layer in enumerate(ens.q.layers):
        for p in layer.parameters():
            assert opt.state[p], i  # every layer has optimizer state
            for key, value in opt.state[p].items():
                old = before[id(p)][key]
                if i >= R.NUM_LAYERS - 2:
                    assert (value[1] == 0).all(), (i, key)
                else:
                    assert torch.equal(value[1], old[1]) and (old[1] != 0).any(), (i, key)
                assert torch.equal(value[0], old[0]) and torch.equal(value[2], old[2]), (i, key)


@pytest.mark.parametrize("optimizer, first_step", [("adam", 1e-3), ("rmsprop", 1e-3 / math.sqrt(1 - 0.99))])
def test_reset_layers_go_on_learning_with_a_fresh_optimizer_step(optimizer, first_step):
    """The optimizer holds the network tensors (a reset writes in place); after a reset the first step of the
    reset layers is a fresh optimizer's (Adam moves every weight by lr, RMSprop by lr / sqrt(1 - alpha)),
    while the layers kept have optimizer history and move differently."""
    ens, opt = trained(2, optimizer=optimizer, lr=1e-3)
    held = {id(p) for p in opt.params}
    assert held == {id(p) for p in ens.q.parameters()}
    R.reset_member(ens, opt, 0, depth=2)
    old = [p.detach().clone() for p in ens.q.parameters()]
    R.dqn_update(ens, opt, batch(seed=99), 0.99, 10.0)
    for i, (p, p0) in enumerate(zip(ens.q.parameters(), old)):
        step = (p[0] - p0[0]).abs()
        moved = step[step > 0]
        if i >= 2 * (R.NUM_LAYERS - 2):  # weight and bias of the 2 reset layers
            assert moved.numel() > 0.2 * step.numel()  # the weights of units that are not silent (ReLU)
            assert torch.allclose(moved.median(), torch.tensor(first_step), rtol=1e-3), i
        elif moved.numel():
            assert not torch.allclose(moved.median(), torch.tensor(first_step), rtol=1e-2), i


# ----------------------------------------------------------------------------- optimizers and clipping
def test_ensemble_rmsprop_matches_torch_rmsprop_per_member():
    torch.manual_seed(0)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    refs = [w[k].detach().clone().requires_grad_(True) for k in range(3)]
    opt = R.EnsembleRMSprop([w], lr=1e-2)
    ref_opts = [torch.optim.RMSprop([r], lr=1e-2) for r in refs]  # torch's defaults: alpha 0.99, eps 1e-8
    targets = torch.randn(3, 4, 5, dtype=torch.float64)
    for step in range(20):
        opt.zero_grad()
        ((w - targets) ** 2 * torch.arange(1, 4).view(3, 1, 1)).sum().backward()
        opt.step()
        for k, (r, o) in enumerate(zip(refs, ref_opts)):
            o.zero_grad()
            ((r - targets[k]) ** 2 * (k + 1)).sum().backward()
            o.step()
    for k in range(3):
        assert torch.allclose(w[k], refs[k], rtol=1e-6, atol=1e-9)
        assert not torch.allclose(w[k], targets[k])  # it moved, but not all the way


def test_ensemble_rmsprop_reset_member_is_a_fresh_rmsprop_for_that_member_only():
    torch.manual_seed(0)
    w = torch.randn(2, 6, requires_grad=True)
    opt = R.EnsembleRMSprop([w], lr=1e-2)
    for _ in range(10):
        opt.zero_grad()
        w.sin().sum().backward()
        opt.step()
    before = opt.state[w]["square_avg"].clone()
    opt.reset_member(1)
    assert (opt.state[w]["square_avg"][1] == 0).all() and torch.equal(opt.state[w]["square_avg"][0], before[0])
    old = w.detach().clone()
    opt.zero_grad()
    w.sin().sum().backward()
    opt.step()
    assert torch.allclose((w[1] - old[1]).abs(), torch.full((6,), 0.1), rtol=1e-4)  # lr / sqrt(1 - 0.99)
    assert not torch.allclose((w[0] - old[0]).abs(), torch.full((6,), 0.1), rtol=1e-2)


def test_ensemble_rmsprop_loaded_goes_on_as_the_optimizer_it_was_saved_from_and_refuses_other_parameters():
    """As EnsembleAdam's (test_rde_common): the state is copied into the optimizer's own tensors, and the next
    steps are the uninterrupted optimizer's, bit for bit; a state of other parameters is refused."""
    torch.manual_seed(0)
    w, b = torch.nn.Parameter(torch.randn(2, 3, 4)), torch.nn.Parameter(torch.randn(2, 4))
    copy = [torch.nn.Parameter(x.detach().clone()) for x in (w, b)]
    opt, loaded = R.EnsembleRMSprop([w, b], lr=1e-2), R.EnsembleRMSprop(copy, lr=1e-2)
    held = [loaded.state[p]["square_avg"] for p in copy]

    def steps(o, params, n):
        for _ in range(n):
            o.zero_grad()
            (params[0].sin().sum() + (params[1] ** 2).sum()).backward()
            o.step()
    steps(opt, [w, b], 5)
    opt.reset_member(1, [w])
    with torch.no_grad():
        for x, y in zip(copy, (w, b)):
            x.copy_(y)
    loaded.load_state_dict(opt.state_dict())
    assert all(loaded.state[p]["square_avg"] is h for p, h in zip(copy, held))  # copied into, not replaced
    assert torch.equal(held[0], opt.state[w]["square_avg"]) and (held[0][1] == 0).all()
    steps(opt, [w, b], 3)
    steps(loaded, copy, 3)
    assert torch.equal(copy[0], w) and torch.equal(copy[1], b)
    other = R.EnsembleRMSprop([torch.nn.Parameter(torch.zeros(2, 5)) for _ in copy], lr=1e-2)
    with pytest.raises(RuntimeError):  # load_checkpoint's "does not fit the run's config"
        loaded.load_state_dict(other.state_dict())
    with pytest.raises(ValueError):
        loaded.load_state_dict([])


@pytest.mark.parametrize("ours, torchs", [("EnsembleAdam", torch.optim.Adam), ("EnsembleRMSprop", torch.optim.RMSprop)])
def test_gradient_clipping_is_torchs_clip_grad_norm_per_member_in_the_gradients_the_step_takes(ours, torchs):
    """Each member's gradients equal torch's clip_grad_norm_ of that member alone, clipped in place in the
    optimizer's own gradient tensors: its next step is torch's optimizer's on the clipped gradients."""
    torch.manual_seed(0)
    params = [torch.randn(3, 4, 5, requires_grad=True), torch.randn(3, 1, 5, requires_grad=True)]
    optimizer = getattr(R, ours)(params, lr=1e-3)
    kept = [p.grad for p in params]
    for p in params:
        p.grad.copy_(torch.randn_like(p) * torch.tensor([0.01, 5.0, 50.0]).view(3, 1, 1))  # member 0 under the cap
    refs = []
    for k in range(3):
        ref = [p[k].detach().clone().requires_grad_(True) for p in params]
        for r, p in zip(ref, params):
            r.grad = p.grad[k].clone()
        torch.nn.utils.clip_grad_norm_(ref, 10.0)
        refs.append(ref)
    R.clip_grad_norm_per_member(optimizer.params, 10.0)
    assert all(p.grad is g for p, g in zip(params, kept))  # in place
    for k in range(3):
        for p, r in zip(params, refs[k]):
            assert torch.allclose(p.grad[k], r.grad, rtol=1e-6)
    assert math.isclose(torch.cat([p.grad[2].flatten() for p in params]).norm().item(), 10.0, rel_tol=1e-5)
    optimizer.step()
    for k in range(3):
        torchs(refs[k], lr=1e-3).step()
        for p, r in zip(params, refs[k]):
            assert torch.allclose(p[k], r, rtol=1e-6, atol=1e-9), (ours, k)


def test_dqn_update_clips_each_members_gradient_before_its_step():
    """dqn_update clips between backward and the step: with a cap far below the gradients' norms, every member's
    step is taken with a gradient of exactly that norm (left in the optimizer's gradients after the step)."""
    ens = tiny(2)
    optimizer = make_optimizer(ens, "adam", 1e-3)
    R.dqn_update(ens, optimizer, batch(), 0.99, 1e-4)
    norms = torch.stack([p.grad.flatten(1).norm(dim=1) for p in optimizer.params]).norm(dim=0)
    assert torch.allclose(norms, torch.full((2,), 1e-4), rtol=1e-3), norms


# ----------------------------------------------------------------------------- networks and losses
def test_the_batched_cnn_is_n_separate_nature_cnns():
    ens = tiny(3, cnn=True, hidden=16)
    obs = batch(cnn=True, B=5)[0]
    q = ens.q(obs)
    assert q.shape == (3, 5, ACT)
    for k in range(3):
        L = ens.q.layers
        net = nn.Sequential(nn.Conv2d(4, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                            nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, 16), nn.ReLU(),
                            nn.Linear(16, ACT))
        with torch.no_grad():
            for conv, layer in zip([net[0], net[2], net[4]], L[:3]):
                conv.weight.copy_(layer.weight[k])
                conv.bias.copy_(layer.bias[k])
            for lin, layer in zip([net[7], net[9]], L[3:]):
                lin.weight.copy_(layer.weight[k].T)
                lin.bias.copy_(layer.bias[k, 0])
        assert torch.allclose(q[k], net(obs.float() / 255), atol=1e-5)


def test_loss_is_per_member_huber_against_the_target_networks_max():
    ens, _ = trained(2)
    obs, action, reward, next_obs, _ = batch(B=6)
    terminal = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    b, gamma = (obs, action, reward, next_obs, terminal), 0.9
    loss, q_mean = R.dqn_loss(ens, b, gamma)
    assert loss.shape == (2,) and q_mean.shape == (2,)
    q, next_q = ens.q(obs), ens.q_target(next_obs)
    for k in range(2):
        total = 0.0
        for j in range(6):
            y = reward[j] + gamma * (1 - terminal[j]) * max(next_q[k, j, a] for a in range(ACT))
            d = abs(q[k, j, action[j]] - y)
            total += (0.5 * d ** 2 if d < 1 else d - 0.5) / 6
        assert torch.allclose(loss[k], total, rtol=1e-5)
        assert torch.allclose(q_mean[k], q[k, torch.arange(6), action].mean())


@pytest.mark.parametrize("cnn", [False, True])
def test_members_learn_independently_from_the_same_minibatch(cnn):
    ens = tiny(2, cnn)
    loss, _ = R.dqn_loss(ens, batch(cnn, B=4), 0.99)
    loss[0].backward()
    for p in ens.q.parameters():
        assert p.grad[0].abs().sum() > 0 and (p.grad[1] == 0).all()
    assert all(p.grad is None for p in ens.q_target.parameters())


@pytest.mark.parametrize("cnn", [False, True])
def test_ensemble_ops_do_not_grow_with_the_number_of_members(cnn):
    """Batched, not a Python loop: one update and one action issue the same torch calls for N = 2 and N = 4."""
    counts = []
    for N in (2, 4):  # (N = 1 acts without a draw: composite_action skips p_select)
        ens = tiny(N, cnn)
        opt = make_optimizer(ens, "adam", 1e-3)
        R.dqn_update(ens, opt, batch(cnn, B=4), 0.99, 10.0)

        class Count(torch.overrides.TorchFunctionMode):
            n = 0

            def __torch_function__(self, func, types, args=(), kwargs=None):
                Count.n += 1
                return func(*args, **(kwargs or {}))

        with Count():
            R.dqn_update(ens, opt, batch(cnn, B=4), 0.99, 10.0)
            R.composite_action(ens, batch(cnn, B=1)[0], 50.0, num_resets=1)
            ens.update_targets(0.005)
        counts.append(Count.n)
    assert counts[0] == counts[1]


def test_target_update_is_a_hard_copy_at_tau_one_and_a_lerp_below():
    ens, _ = trained(2)
    target = [p.clone() for p in ens.q_target.parameters()]
    ens.update_targets(0.25)
    for t, t0, s in zip(ens.q_target.parameters(), target, ens.q.parameters()):
        assert torch.allclose(t, t0 + 0.25 * (s - t0), atol=1e-7) and not torch.equal(t, s)
    ens.update_targets(1.0)
    assert all(torch.equal(t, s) for t, s in zip(ens.q_target.parameters(), ens.q.parameters()))


# ----------------------------------------------------------------------------- composition (Eq. 2) and epsilon
def rigged(q_per_member):
    """Members whose Q-values are constants (the output biases), whatever the observation."""
    ens = tiny(len(q_per_member), hidden=4)
    with torch.no_grad():
        for layer in ens.q.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        ens.q.layers[-1].bias[:, 0, :] = torch.tensor(q_per_member)
    return ens


def frequencies(ens, num_resets, beta, epsilon=0.0, n=3000):
    torch.manual_seed(0)
    np.random.seed(0)
    actions, members = np.zeros(ACT), np.zeros(ens.num_members + 1)
    for _ in range(n):
        action, chosen = R.select_action(ens, np.zeros(OBS, np.float32), epsilon, beta, num_resets, ACT, "cpu")
        actions[action] += 1
        members[-1 if chosen is None else chosen] += 1
    return actions / n, members / n


def test_uniform_before_the_first_reset_then_softmax_of_the_oldest_members_q():
    # member 0 proposes action 0 and prefers it; member 1 proposes action 1 and prefers it
    ens = rigged([[2.0, 1.0, 0.0, 0.0], [1.0, 3.0, 0.0, 0.0]])
    beta = 2.0
    assert abs(frequencies(ens, 0, beta)[1][0] - 0.5) < 0.04  # before the first reset: uniform
    p1 = 1 / (1 + math.exp(-beta * (1 - 1 / 3)))  # member 1 oldest: scores [1, 3] / 3
    p0 = 1 / (1 + math.exp(-beta * (1 - 1 / 2)))  # member 0 oldest: scores [2, 1] / 2
    actions, members = frequencies(ens, 1, beta)
    assert abs(members[1] - p1) < 0.02 and np.allclose(actions[:2], members[:2])  # the proposal of the chosen
    assert abs(frequencies(ens, 2, beta)[1][0] - p0) < 0.02
    assert abs(frequencies(ens, 3, beta)[1][1] - p1) < 0.02
    assert abs(frequencies(ens, 1, 0.0)[1][0] - 0.5) < 0.04  # beta = 0: uniform
    assert frequencies(ens, 1, 300.0)[1][1] > 0.99


def test_epsilon_is_applied_before_composition():
    """A random action with probability epsilon, else the composite agent's; not an epsilon-greedy proposal per
    member followed by selection (which would favour the best proposal: P(best) = 1 - (eps * 3/4)^2 = 0.86)."""
    ens = rigged([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 2.0, 0.0]])  # both members propose action 2
    actions, members = frequencies(ens, 1, 50.0, epsilon=0.5, n=4000)
    assert abs(actions[2] - (0.5 + 0.5 / ACT)) < 0.03
    assert abs(members[-1] - 0.5) < 0.03  # the random steps involve no member
    actions, members = frequencies(ens, 1, 50.0, epsilon=1.0, n=800)
    assert members[-1] == 1.0 and actions.min() > 0.15


def test_epsilon_schedule_is_linear_then_constant():
    assert R.linear_schedule(1.0, 0.01, 10_000, 0) == 1.0
    assert math.isclose(R.linear_schedule(1.0, 0.01, 10_000, 5000), 0.505)
    assert R.linear_schedule(0.9, 0.05, 100_000, 100_000) == 0.05 == R.linear_schedule(0.9, 0.05, 100_000, 10**6)


# ----------------------------------------------------------------------------- replay buffer
def test_vector_buffer_keeps_whole_transitions_and_bootstraps_through_truncation():
    """Vectors: a slot per transition (s_t, a_t, r_t, terminal, s_{t+1}); the ring of 10 keeps the last 10 of 11."""
    rb = R.ReplayBuffer(10, (2,), torch.float32, 1, "cpu")
    assert rb.frames.shape == rb.next_frames.shape == (10, 2)
    transitions, order, t = {}, [], 0
    for episode, length, end in [(0, 3, "truncated"), (1, 2, "terminated"), (2, 6, "truncated")]:
        obs = np.array([episode, 0], np.float32)
        for i in range(length):
            nxt = np.array([episode, i + 1], np.float32)
            rb.add(obs, t % ACT, float(t), end == "terminated" and i == length - 1, nxt, i == length - 1)
            transitions[(episode, i)] = (t % ACT, float(t), float(end == "terminated" and i == length - 1), i + 1)
            order.append((episode, i))
            obs, t = nxt, t + 1
    obs, action, reward, next_obs, terminal = rb.sample(2000)
    seen = set()
    for o, a, r, n, d in zip(obs.tolist(), action.tolist(), reward.tolist(), next_obs.tolist(), terminal.tolist()):
        key = (int(o[0]), int(o[1]))
        assert transitions[key] == (a, r, d, int(n[1])) and n[0] == o[0], key  # a stored transition, whole
        seen.add(key)
    assert seen == set(order[-10:])  # every stored one is drawn, nothing else: the first was overwritten


def test_atari_wrapper_chain_and_frame_buffer_on_a_real_rom():
    """MsPacman with random actions: stacked 84x84 uint8 frames, rewards clipped to [-1, 1] for learning, a
    learning terminal on each life lost while the game goes on, and a buffer of single frames whose rebuilt
    stacks equal what the environment returned, across lives, games and the wrap of the ring."""
    env = R.make_env("ALE/MsPacman-v5", "atari")
    assert env.observation_space.shape == ATARI_OBS and env.observation_space.dtype == np.uint8
    rb = R.ReplayBuffer(300, ATARI_OBS[1:], torch.uint8, 4, "cpu")
    assert rb.frames.shape == (300, 84, 84) and rb.frames.dtype == torch.uint8
    frame_bytes = sum(t.numel() * t.element_size() for t in [rb.frames])
    other_bytes = sum(t.numel() * t.element_size() for t in [rb.action, rb.reward, rb.terminal, rb.first, rb.valid])
    assert other_bytes < 0.01 * frame_bytes  # one frame per slot is all the image memory there is
    obs, info = env.reset(seed=0)
    lives, games, life_losses, raw, clipped, game_return, transitions = info["lives"], 0, 0, set(), set(), 0.0, set()
    for step in range(1500):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, info = env.step(action)
        r, terminal = R.for_learning(reward, terminated, info["lives"], lives, atari=True, reward_scale=1.0)
        assert terminal == (terminated or info["lives"] < lives)
        life_losses += info["lives"] < lives and not terminated
        raw.add(float(reward))
        clipped.add(r)
        game_return += float(reward)
        lives = info["lives"]
        rb.add(obs, action, r, terminal, next_obs, terminated or truncated)
        transitions.add((obs.tobytes(), action, r, float(terminal), next_obs.tobytes()))
        i = rb.newest
        stack, next_stack = rb._stack(torch.tensor([i])), rb._stack(torch.tensor([(i + 1) % 300]))
        assert np.array_equal(rb.frames[stack][0].numpy(), obs)
        assert np.array_equal(rb.frames[next_stack][0].numpy(), next_obs)
        obs = next_obs
        if terminated or truncated:
            games += 1
            assert game_return > 10  # the logged return is the whole game's, unclipped
            obs, info = env.reset()
            lives, game_return = info["lives"], 0.0
            if games == 2:
                break
    assert games == 2 and life_losses >= 2 and max(raw) >= 10 and clipped <= {-1.0, 0.0, 1.0} and 1.0 in clipped
    o, a, r, n, d = rb.sample(500)
    for k in range(500):  # every sampled transition is one that happened: no stack straddles a game or the ring
        assert (o[k].numpy().tobytes(), int(a[k]), float(r[k]), float(d[k]), n[k].numpy().tobytes()) in transitions


# ----------------------------------------------------------------------------- MiniGrid observations
@pytest.mark.parametrize("task", R.MINIGRID_TASKS)
def test_minigrid_observation_encodes_image_direction_and_mission(task):
    from minigrid.core.constants import COLOR_NAMES, COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX
    assert list(R.IMAGE_SCALE) == [max(OBJECT_TO_IDX.values()), max(COLOR_TO_IDX.values()), max(STATE_TO_IDX.values())]
    assert set(COLOR_NAMES) <= set(R.MISSION_WORDS)
    env = R.make_env(task, "minigrid")
    raw = env.unwrapped
    obs, _ = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape == (147 + 4 + len(R.MISSION_WORDS),) and obs.dtype == np.float32
    assert 0 <= obs.min() and obs.max() <= 1
    image = raw.gen_obs()
    assert np.allclose(obs[:147], (image["image"] / R.IMAGE_SCALE).ravel())
    assert obs[147:151].tolist() == np.eye(4)[raw.agent_dir].tolist()
    words = set(raw.mission.split())
    assert obs[151:].tolist() == [float(w in words) for w in R.MISSION_WORDS] and obs[151:].sum() >= 2
    for t in range(1, 101):  # at most 100 steps (Table 8): turning left (action 0) never ends an episode
        _, _, terminated, truncated, _ = env.step(0)
        if terminated or truncated:
            break
    assert truncated and t == 100


def test_gotodoor_mission_reaches_the_network():
    env = R.make_env("MiniGrid-GoToDoor-8x8-v0", "minigrid")
    colours = {}
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        colour = env.unwrapped.mission.split()[3]  # "go to the <colour> door"
        on = [w for w, x in zip(R.MISSION_WORDS, obs[151:]) if x and w in ["red", "green", "blue", "purple",
                                                                            "yellow", "grey"]]
        assert on == [colour]
        colours[colour] = obs
    assert len(colours) >= 3
    # the same view with another target door gives other Q-values: the mission is an input of the network
    ens = R.Ensemble(2, env.observation_space.shape, 7, 16, cnn=False)
    a, b = list(colours.values())[:2]
    b = np.concatenate([a[:151], b[151:]])
    qa, qb = ens.q(torch.tensor(a)[None]), ens.q(torch.tensor(b)[None])
    assert not torch.allclose(qa, qb)


# ----------------------------------------------------------------------------- names and per-task defaults
@pytest.mark.parametrize("name, env_id, interval, depth", [
    ("Pong", "ALE/Pong-v5", 80_000, 2), ("pong", "ALE/Pong-v5", 80_000, 2), ("MsPacman", "ALE/MsPacman-v5", 40_000, 1),
    ("Ms Pacman", "ALE/MsPacman-v5", 40_000, 1), ("ALE/Asterix-v5", "ALE/Asterix-v5", 40_000, 2),
    ("Alien", "ALE/Alien-v5", 80_000, 1), ("bank_heist", "ALE/BankHeist-v5", 80_000, 2),
    ("UpNDown", "ALE/UpNDown-v5", 40_000, 1)])
def test_atari_names_and_per_game_defaults_of_tables_6_and_7(name, env_id, interval, depth):
    args = R.parse_args(["--env", name])
    assert (args.env_id, args.family, args.reset_interval, args.reset_depth) == (env_id, "atari", interval, depth)
    assert args.checkpoint_interval == 25_000  # a 100k-step run checkpoints before it ends
    assert (args.lr, args.batch_size, args.buffer_size, args.learning_starts, args.optimizer, args.tau,
            args.target_update_interval, args.exploration_steps, args.total_timesteps, args.max_grad_norm,
            args.hidden_size, args.beta, args.num_members) == (1e-4, 32, 100_000, 10_000, "adam", 0.005, 1, 10_000,
                                                               100_000, 10.0, 512, 50.0, 2)


def test_all_26_games_resolve_and_tables_6_7_cover_them():
    assert len(R.ATARI_100K) == 26 and R.RESET_INTERVAL_40K <= set(R.ATARI_100K) and len(R.RESET_INTERVAL_40K) == 12
    assert R.RESET_LAST_2 <= set(R.ATARI_100K) and len(R.RESET_LAST_2) == 9
    import ale_py
    gym.register_envs(ale_py)
    for game in R.ATARI_100K:
        env_id, family = R.resolve_env(game.upper(), pytest.fail)
        assert family == "atari" and env_id in gym.registry


@pytest.mark.parametrize("name, interval", [("MiniGrid-GoToDoor-8x8-v0", 200_000), ("LavaCrossingS9N1", 200_000),
                                            ("MiniGrid-SimpleCrossingS9N1-v0", 100_000), ("fourrooms", 100_000),
                                            ("MiniGrid-LavaGapS7-v0", 200_000), ("MiniGrid-DoorKey-5x5-v0", 200_000)])
def test_minigrid_names_and_table_8_defaults(name, interval):
    args = R.parse_args(["--env", name, "--lr", "3e-4"])
    assert args.family == "minigrid" and args.env_id.startswith("MiniGrid-") and args.reset_interval == interval
    assert (args.optimizer, args.lr, args.batch_size, args.buffer_size, args.start_e, args.end_e,
            args.exploration_steps, args.target_update_interval, args.tau, args.reset_depth) == (
        "rmsprop", 3e-4, 256, 500_000, 0.9, 0.05, 100_000, 1000, 1.0, "all")  # a flag given wins
    assert args.checkpoint_interval == 100_000


# ----------------------------------------------------------------------------- end to end
TINY = ["--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200", "--eval-episodes", "2",
        "--no-progress-bar"]


def test_cartpole_rde_run_updates_and_resets_as_scheduled(tmp_run):
    # N=2, RR=1, T_reset=400: resets every 200 env steps, members 0, 1, 0, 1
    R.main(TINY + ["--env", "CartPole-v1", "--total-timesteps", "800", "--reset-interval", "400",
                   "--eval-interval", "400", "--exploration-steps", "600", "--log-dir", tmp_run])
    resets = read_csv(os.path.join(tmp_run, "resets.csv"))
    assert [(int(r["global_step"]), int(r["member"])) for r in resets] == [(200, 0), (400, 1), (600, 0), (800, 1)]
    assert [int(r["grad_step"]) for r in resets] == [0, 200, 400, 600]  # updates from step 201 on
    evals = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert [int(e["global_step"]) for e in evals] == [400, 800]
    assert all(math.isfinite(float(e["return_mean"])) and float(e["return_mean"]) >= 8 for e in evals)
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert sum(int(r["episodic_length"]) for r in progress) == int(progress[-1]["global_step"])
    learning = [r for r in progress if int(r["global_step"]) > 200]
    assert learning and all(math.isfinite(float(r["q_loss"])) and int(r["grad_step"]) == int(r["global_step"]) - 200
                            for r in learning)
    for r in progress:  # epsilon: 1 while collecting, then linear from 1 to 0.05 over 600 steps
        expected = 1.0 if int(r["global_step"]) <= 200 else 1 - 0.95 * int(r["global_step"]) / 600
        assert math.isclose(float(r["epsilon"]), max(expected, 0.05), abs_tol=1e-5)
    p = np.array([[float(r["p_select_0"]), float(r["p_select_1"])] for r in learning if r["p_select_0"] != ""])
    assert len(p) and np.allclose(p.sum(1), 1.0)
    assert all(r["p_select_0"] == "" for r in progress if int(r["global_step"]) <= 200)  # no member acted yet
    # j resets done: the oldest is member j % N; a row at a reset step comes before that step's reset
    assert all(int(r["oldest"]) == (int(r["global_step"]) - 1) // 200 % 2 for r in progress)
    config = json.load(open(os.path.join(tmp_run, "config.json")))
    assert config["method"] == "RDE+DQN" and config["script"] == "rde_dqn" and config["family"] == "classic"
    assert config["optimizer"] == "adam"
    assert config["reset_depth"] == "all" and config["lr"] == 2.5e-4


def test_minigrid_rde_run_with_rmsprop_and_resets(tmp_run, monkeypatch):
    # GoToDoor with Table 8's optimizer; RR=0.5, T_reset=100: resets every 100 env steps
    depths, reset_member = [], R.reset_member
    monkeypatch.setattr(R, "reset_member", lambda ens, opt, k, depth: (depths.append(depth), reset_member(ens, opt, k,
                                                                                                       depth)))
    R.main(TINY + ["--env", "MiniGrid-GoToDoor-8x8-v0", "--total-timesteps", "500", "--reset-interval", "100",
                   "--replay-ratio", "0.5", "--reset-depth", "2", "--eval-interval", "500", "--target-update-interval",
                   "50", "--log-dir", tmp_run])
    config = json.load(open(os.path.join(tmp_run, "config.json")))
    assert (config["method"], config["optimizer"], config["reset_depth"], config["buffer_size"]) == (
        "RDE+DQN", "rmsprop", 2, 500_000)
    resets = read_csv(os.path.join(tmp_run, "resets.csv"))
    assert [(int(r["global_step"]), int(r["member"])) for r in resets] == [(100, 0), (200, 1), (300, 0), (400, 1),
                                                                         (500, 0)]
    assert [int(r["grad_step"]) for r in resets] == [0, 0, 50, 100, 150] and depths == [2] * 5
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert all(int(r["episodic_length"]) <= 100 for r in progress)
    assert any(r["q_loss"] != "" and math.isfinite(float(r["q_loss"])) for r in progress)
    evals = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert [int(e["global_step"]) for e in evals] == [500] and 0 <= float(evals[0]["return_mean"]) <= 1


def test_atari_tiny_run_trains_the_cnn_and_evaluates_whole_games(tmp_run):
    R.main(["--env", "Pong", "--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "4",
            "--hidden-size", "16", "--reset-interval", "100", "--eval-episodes", "1", "--eval-interval", "300",
            "--no-progress-bar", "--log-dir", tmp_run])
    resets = read_csv(os.path.join(tmp_run, "resets.csv"))
    assert [int(r["global_step"]) for r in resets] == [50, 100, 150, 200, 250, 300]  # 100 / (2 * 1)
    assert [int(r["grad_step"]) for r in resets] == [0, 0, 0, 0, 50, 100]  # the CNN took gradient steps
    evals = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert -21 <= float(evals[0]["return_mean"]) <= -15  # a whole game of Pong, unclipped score difference
    assert json.load(open(os.path.join(tmp_run, "config.json")))["reset_depth"] == 2


@pytest.mark.parametrize("flags, method, members, rr", [
    (["--num-members", "1", "--reset-interval", "0"], "DQN", [], 1.0),
    (["--num-members", "1", "--reset-interval", "150", "--replay-ratio", "0.5"], "SR+DQN", [0, 0], 0.5),
    (["--num-members", "3", "--reset-interval", "600", "--replay-ratio", "2"], "RDE+DQN", [0, 1, 2, 0, 1, 2], 2.0),
])
def test_dqn_sr_dqn_and_rde_dqn_flag_settings_run(tmp_run, flags, method, members, rr):
    R.main(TINY + ["--env", "CartPole-v1", "--total-timesteps", "600", "--eval-interval", "600", "--log-dir",
                   tmp_run] + flags)
    assert json.load(open(os.path.join(tmp_run, "config.json")))["method"] == method
    assert [int(r["member"]) for r in read_csv(os.path.join(tmp_run, "resets.csv"))] == members
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert all(int(r["grad_step"]) == int(max(0, int(r["global_step"]) - 200) * rr) for r in progress)
    assert int(progress[-1]["global_step"]) > 400
    assert len(read_csv(os.path.join(tmp_run, "evals.csv"))) == 1


def test_runs_with_the_same_seed_write_the_same_logs(tmp_path):
    logs = []
    for name in ["a", "b"]:
        run = str(tmp_path / name)
        R.main(TINY + ["--env", "CartPole-v1", "--total-timesteps", "500", "--reset-interval", "300",
                       "--eval-interval", "250", "--log-dir", run])
        logs.append([[{k: v for k, v in r.items() if k != "SPS"} for r in read_csv(os.path.join(run, f))]
                     for f in ["progress.csv", "evals.csv", "resets.csv"]])
    assert logs[0] == logs[1] and len(logs[0][0]) > 5 and len(logs[0][2]) == 3


# ----------------------------------------------------------------------------- checkpoints on MiniGrid and Atari
def stop_at_the_second_checkpoint_and_resume(flags, tmp_path, monkeypatch):
    """stop_at_the_second_checkpoint, then the stopped run resumed from its first checkpoint."""
    whole, stopped, steps = stop_at_the_second_checkpoint(R, flags, tmp_path, monkeypatch)
    R.main(["--resume", stopped, "--no-progress-bar"])
    return whole, stopped, steps


def logs_without_sps(run_dir):
    return {name: [{k: v for k, v in r.items() if k != "SPS"} for r in read_csv(os.path.join(run_dir, name))]
            for name in ["progress.csv", "evals.csv", "resets.csv"]}


def on_both_sides(rows, step):
    steps = [int(r["global_step"]) for r in rows]
    return min(steps) <= step < max(steps)


def test_minigrid_run_stopped_and_resumed_writes_the_uninterrupted_logs(tmp_path, monkeypatch):
    # GoToDoor with Table 8's RMSprop and hard target copies; resets every 100 steps, evaluations every 150
    flags = TINY + ["--env", "MiniGrid-GoToDoor-8x8-v0", "--total-timesteps", "700", "--learning-starts", "100",
                    "--reset-interval", "100", "--replay-ratio", "0.5", "--target-update-interval", "50",
                    "--eval-interval", "150", "--checkpoint-interval", "200"]
    whole, stopped, steps = stop_at_the_second_checkpoint_and_resume(flags, tmp_path, monkeypatch)
    logs = logs_without_sps(whole)
    assert logs_without_sps(stopped) == logs
    assert 200 <= steps[0] < 400 <= steps[1] < 600
    assert on_both_sides(logs["resets.csv"], steps[0]) and on_both_sides(logs["evals.csv"], steps[0])
    assert any(float(r["episodic_return"]) > 0 for r in logs["progress.csv"])  # some doors were reached
    assert on_both_sides([r for r in logs["progress.csv"] if r["q_loss"] != ""], steps[0])  # learning on both


def test_atari_run_stopped_and_resumed_at_whole_game_ends_writes_the_uninterrupted_logs(tmp_path, monkeypatch):
    """Breakout (five lives, short random games): checkpoints wait for the end of a whole game, never a lost
    life, and the resumed run, with fresh environments reset with the episode seed, goes on as the whole run."""
    flags = ["--env", "Breakout", "--total-timesteps", "700", "--learning-starts", "300", "--batch-size", "4",
             "--hidden-size", "16", "--reset-interval", "50", "--replay-ratio", "0.25", "--eval-episodes", "1",
             "--eval-interval", "300", "--eval-epsilon", "0.5", "--checkpoint-interval", "200", "--no-progress-bar"]
    whole, stopped, steps = stop_at_the_second_checkpoint_and_resume(flags, tmp_path, monkeypatch)
    logs = logs_without_sps(whole)
    assert logs_without_sps(stopped) == logs
    games = [int(r["global_step"]) for r in logs["progress.csv"]]
    assert steps[0] in games and steps[1] in games and steps[0] > 200  # whole games end there; 200 is no game end
    buffer = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)["buffer"]
    assert buffer["terminal"].sum() > len(games) and buffer["new_episode"]  # life losses came before it
    frames = buffer["frames"]  # of the last checkpoint, steps[1]: a slot per step and per game begun, no more
    assert len(frames) == steps[1] + sum(g <= steps[1] for g in games) < 701
    assert frames.untyped_storage().nbytes() == frames.nbytes  # the file holds the filled slots only
    assert on_both_sides(logs["resets.csv"], steps[0]) and on_both_sides(logs["evals.csv"], steps[0])
    assert on_both_sides([r for r in logs["progress.csv"] if r["q_loss"] != ""], steps[0])  # the CNN learned on both


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("flags, message", [
    (["--env", "no-such-game"], "unknown environment 'no-such-game'"),
    (["--env", "Pendulum-v1"], "no discrete action space"),
    (["--replay-ratio", "0"], "argument --replay-ratio: need a finite number > 0, got '0'"),
    (["--replay-ratio", "-1"], "argument --replay-ratio: need a finite number > 0, got '-1'"),
    (["--num-members", "0"], "argument --num-members: need a whole number >= 1, got '0'"),
    (["--num-members", "1.5"], "argument --num-members: need a whole number >= 1, got '1.5'"),
    (["--batch-size", "x"], "argument --batch-size: need a whole number >= 1, got 'x'"),
    (["--target-update-interval", "0"], "argument --target-update-interval: need a whole number >= 1, got '0'"),
    (["--exploration-steps", "0"], "argument --exploration-steps: need a whole number >= 1, got '0'"),
    (["--reset-interval", "-5"], "argument --reset-interval: need a whole number >= 0, got '-5'"),
    (["--learning-starts", "-1"], "argument --learning-starts: need a whole number >= 0, got '-1'"),
    (["--checkpoint-interval", "-1"], "argument --checkpoint-interval: need a whole number >= 0, got '-1'"),
    (["--reset-depth", "x"], "argument --reset-depth: invalid choice: 'x' (choose from 1, 2, 3, 4, 5, 'all')"),
    (["--reset-depth", "6"], "argument --reset-depth: invalid choice: 6 (choose from 1, 2, 3, 4, 5, 'all')"),
    (["--reset-depth", "-1"], "argument --reset-depth: invalid choice: '-1' (choose from 1, 2, 3, 4, 5, 'all')"),
    (["--seed", "-1"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '-1'"),
    (["--seed", "1e12"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '1e12'"),
    (["--gamma", "1.5"], "argument --gamma: need a finite number >= 0 and <= 1, got '1.5'"),
    (["--tau", "0"], "argument --tau: need a finite number > 0 and <= 1, got '0'"),
    (["--max-grad-norm", "0"], "argument --max-grad-norm: need a finite number > 0, got '0'"),
    (["--lr", "inf"], "argument --lr: need a finite number > 0, got 'inf'"),
    (["--reward-scale", "nan"], "argument --reward-scale: need a finite number > 0, got 'nan'"),
    (["--beta", "nan"], "argument --beta: need a finite number, got 'nan'"),
    (["--start-e", "1.5"], "argument --start-e: need a finite number >= 0 and <= 1, got '1.5'"),
    (["--end-e", "-0.1"], "argument --end-e: need a finite number >= 0 and <= 1, got '-0.1'"),
    (["--eval-epsilon", "2"], "argument --eval-epsilon: need a finite number >= 0 and <= 1, got '2'"),
    (["--threads", "-1"], "argument --threads: need a whole number >= 0, got '-1'"),
])
def test_bad_input_exits_with_one_line(tmp_path, flags, message):
    r = run_cli("rde_dqn", *flags, cwd=tmp_path)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("rde_dqn.py: error:"), r.stderr
    assert "Traceback" not in r.stderr
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.parametrize("name, close", [("Pongg", "Pong"), ("FourRoom", "FourRooms"), ("CartPol-v1", "CartPole-v1"),
                                         ("MiniGrid-FourRoom-v0", "MiniGrid-FourRooms-v0")])
def test_unknown_env_answers_with_the_closest_names(tmp_path, name, close):
    r = run_cli("rde_dqn", "--env", name, cwd=tmp_path)
    line = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in line and f"unknown environment '{name}' (did you mean {close}" in line
    assert len(line) < 400  # the closest names, not the list of every game and task


@pytest.mark.parametrize("name, env_id", [("BreakoutNoFrameskip-v4", "ALE/Breakout-v5"), ("Pong-v0", "ALE/Pong-v5"),
                                          ("ALE/MsPacman-v5", "ALE/MsPacman-v5"), ("ALE/Tetris-v5", "ALE/Tetris-v5")])
def test_every_registered_ale_id_runs_its_game_under_the_atari_100k_protocol(name, env_id):
    """Variants of an ALE id differ in frame skip and sticky actions only, which make_env sets itself."""
    assert R.resolve_env(name, pytest.fail) == (env_id, "atari")
    args = R.parse_args(["--env", name])
    assert (args.env_id, args.family, args.total_timesteps, args.batch_size) == (env_id, "atari", 100_000, 32)
    env = R.make_env(env_id, "atari")
    assert env.observation_space.shape == (4, 84, 84)
    assert env.unwrapped._frameskip == 1 and env.spec.kwargs["repeat_action_probability"] == 0.0
    env.close()
