"""rde_wcsac.py: the WCSAC ensemble, its resets, the CVaR and cost targets, the safe composition,
the environments (built-in speed-limit tasks; Safety-Gymnasium where it is missing: the real package is tested in
test_safety_gymnasium.py, on the safety stack), end-to-end runs and bad input."""
import json
import math
import os
import sys

import numpy as np
import pytest
import torch

from conftest import linear_stack, load, read_csv, run_cli, unfinished

R = load("rde_wcsac")
OBS, ACT = 3, 2


def tiny(N, hidden=8, seed=0, risk_level=0.5):
    torch.manual_seed(seed)
    return R.Ensemble(N, OBS, ACT, hidden, np.full(ACT, -2.0), np.full(ACT, 2.0), alpha_init=1.0, lambda_init=0.7,
                      risk_level=risk_level)


def batch(B=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 4 - 2, torch.randn(B, generator=g),
            (torch.rand(B, generator=g) < 0.4).float(), torch.randn(B, OBS, generator=g),
            (torch.rand(B, generator=g) < 0.2).float())


def member_tensors(ens, k):
    """Every tensor of member k: actor, critics, safety critics, their targets, temperature, multiplier."""
    return {name: p[k].detach().clone() for name, p in ens.named_parameters()}


def trained(N):
    ens = tiny(N)
    opt = R.make_optimizers(ens, 1e-2, 1e-2)
    for i in range(5):
        R.wcsac_update(ens, opt, batch(seed=i), 0.99, 0.1, -float(ACT), 0.5)
    return ens, opt


# ----------------------------------------------------------------------------- resets
@pytest.mark.parametrize("N, k", [(1, 0), (2, 0), (2, 1), (3, 2)])
def test_reset_leaves_member_k_exactly_as_freshly_built_and_no_other_member_changes(N, k):
    """Every member's parameters are drawn by `init_member` alone, so a fresh one-member ensemble built
    from the same RNG state must equal member k after its reset, bit for bit: actor, reward twins,
    safety critic (mean and variance nets), all targets, temperature and Lagrange multiplier."""
    ens, opt = trained(N)
    before = [member_tensors(ens, j) for j in range(N)]
    torch.manual_seed(1234)
    R.reset_member(ens, opt, k)
    torch.manual_seed(1234)
    fresh = member_tensors(R.Ensemble(1, OBS, ACT, 8, np.full(ACT, -2.0), np.full(ACT, 2.0), 1.0, 0.7, 0.5), 0)
    after = member_tensors(ens, k)
    assert after.keys() == fresh.keys()
    assert {"lagrange", "log_alpha"} <= set(fresh) and any(n.startswith("safety_target.") for n in fresh)
    for name in fresh:
        assert torch.equal(after[name], fresh[name]), name
        assert not torch.equal(after[name], before[k][name]), name  # it was re-drawn, not left alone
    for j in range(N):
        if j != k:
            for name, value in member_tensors(ens, j).items():
                assert torch.equal(value, before[j][name]), (j, name)
    for target, source in ens.target_pairs():
        assert torch.equal(target[k], source[k])
    assert math.isclose(ens.log_alpha[k].exp().item(), 1.0)
    assert math.isclose(ens.multiplier()[k].item(), 0.7, rel_tol=1e-6)


def test_reset_clears_optimizer_state_of_member_k_only():
    ens, opt = trained(3)
    assert set(opt) == {"actor", "critic", "safety", "alpha", "lambda"}
    before = {name: {id(p): {key: v.clone() for key, v in o.state[p].items()} for p in o.state}
              for name, o in opt.items()}
    R.reset_member(ens, opt, 1)
    for name, o in opt.items():
        assert len(o.state) > 0, name
        for p, state in o.state.items():
            assert state["step"][1] == 0 and (state["exp_avg"][1] == 0).all() and (state["exp_avg_sq"][1] == 0).all()
            for key, value in state.items():
                for j in (0, 2):
                    assert torch.equal(value[j], before[name][id(p)][key][j])


def test_reset_member_goes_on_learning_with_the_optimizers_holding_its_tensors():
    ens, opt = trained(2)
    held = {id(p) for o in opt.values() for p in o.params}
    assert held == {id(p) for p in [*ens.actor.parameters(), *ens.critic.parameters(), *ens.safety.parameters(),
                                    ens.log_alpha, ens.lagrange]}
    R.reset_member(ens, opt, 0)
    old = [p.detach().clone() for p in [*ens.actor.parameters(), *ens.safety.parameters(), ens.lagrange]]
    R.wcsac_update(ens, opt, batch(seed=99), 0.99, 0.1, -float(ACT), 0.5)
    for p, p0 in zip([*ens.actor.parameters(), *ens.safety.parameters(), ens.lagrange], old):
        step = (p[0] - p0[0]).abs()
        moved = step[step > 0]
        assert moved.numel() > 0.5 * step.numel()  # the new weights train
        # a first Adam step (fresh moments and step count) moves every weight by lr
        assert torch.allclose(moved.median(), torch.tensor(1e-2), rtol=1e-3)


# ----------------------------------------------------------------------------- WCSAC: CVaR, targets, budget
def upper_tail_mean(a, n=200_001):
    """E[X | X >= Phi^-1(1 - a)] for X ~ N(0, 1), by bisection on math.erf and the trapezoid rule."""
    lo, hi = -12.0, 12.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 0.5 * math.erfc(mid / math.sqrt(2)) > a else (lo, mid)  # P(X > mid) > a
    x = np.linspace(lo, lo + 14.0, n)
    return np.trapezoid(x * np.exp(-x * x / 2) / math.sqrt(2 * math.pi), x) / a


@pytest.mark.parametrize("a, table", [(0.5, 0.7979), (0.1, 1.7550), (0.9, 0.1950), (0.01, None), (0.25, None),
                                      (0.75, None)])
def test_cvar_weight_is_the_mean_of_the_worst_alpha_tail_of_a_standard_normal(a, table):
    w = R.cvar_weight(a)
    if table is not None:
        assert abs(w - table) < 5e-5
    assert math.isclose(w, upper_tail_mean(a), rel_tol=1e-6)


def test_cvar_weight_at_risk_level_one_is_the_mean_and_the_ensemble_uses_it():
    assert R.cvar_weight(1.0) == 0.0
    ens = tiny(2, risk_level=0.1)
    obs, action = torch.randn(4, OBS), torch.rand(4, ACT)
    mean, var = ens.qc(obs, action)
    assert torch.allclose(ens.cvar(obs, action), mean + 1.7549833 * var.sqrt())
    assert (var > 0).all()


def test_variance_is_positive_and_finite_for_any_network_output():
    ens = tiny(1, hidden=4)
    with torch.no_grad():
        for bias in [-1e4, -30.0, 0.0, 30.0, 1e4]:
            ens.safety[2].bias.fill_(bias)
            _, var = ens.qc(torch.randn(3, OBS), torch.rand(3, ACT))
            assert (var >= R.VAR_MIN).all() and (var <= R.VAR_MAX).all() and torch.isfinite(var.sqrt()).all()


def test_cost_targets_on_hand_made_numbers():
    cost = torch.tensor([0.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    next_qc = torch.tensor([2.0, 3.0, 3.0, 3.0], dtype=torch.float64)
    next_vc = torch.tensor([0.5, 1.0, 1.0, 1.0], dtype=torch.float64)
    qc = torch.tensor([1.0, 2.0, 2.0, 0.5], dtype=torch.float64)
    not_done = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    mean, var = R.cost_targets(cost, next_qc, next_vc, qc, 0.9, not_done)
    # 0: 0 + .9*2;  var 0 + 0 + .81*.5 + .81*4 - 1.   1: 1 + .9*3;  var 1 + 2*.9*3 + .81 + .81*9 - 4.
    # 2, 3: terminal, C' = 0: mean c, var c^2 - Q_c^2 (1 - 4 < 0 is clamped to VAR_MIN; 1 - .25).
    assert torch.allclose(mean, torch.tensor([1.8, 3.7, 1.0, 1.0], dtype=torch.float64))
    assert torch.allclose(var, torch.tensor([2.645, 10.5, R.VAR_MIN, 0.75], dtype=torch.float64))


def test_variance_target_vanishes_at_the_fixed_point_of_a_deterministic_cost():
    # cost 1 at every step forever: Q_c = 1 / (1 - gamma) and V_c = 0 must reproduce themselves
    gamma = 0.95
    q = torch.tensor([1 / (1 - gamma)], dtype=torch.float64)
    mean, var = R.cost_targets(torch.ones(1, dtype=torch.float64), q, torch.zeros(1, dtype=torch.float64), q, gamma,
                               torch.ones(1, dtype=torch.float64))
    assert torch.allclose(mean, q) and var.item() <= 1e-7


def test_gaussian_w2_is_the_closed_form_and_zero_only_at_equality():
    m, v, m2, v2 = torch.tensor([0.3, 1.0, 2.0]), torch.tensor([0.5, 2.0, 1.0]), torch.tensor([0.3, 0.0, 1.0]), \
        torch.tensor([0.5, 0.5, 4.0])
    w2 = R.gaussian_w2(m, v, m2, v2)
    assert torch.allclose(w2, (m - m2) ** 2 + v + v2 - 2 * (v * v2).sqrt())
    assert w2[0] == 0 and (w2[1:] > 0).all()


@pytest.mark.parametrize("limit, gamma, T, expected", [(25.0, 0.99, 1000, 2.499892), (25.0, 1.0, 1000, 25.0),
                                                       (10.0, 0.9, 1, 10.0), (0.0, 0.99, 1000, 0.0)])
def test_per_episode_limit_becomes_the_per_step_discounted_budget(limit, gamma, T, expected):
    d = R.cost_budget(limit, gamma, T)
    assert math.isclose(d, sum(limit / T * gamma ** t for t in range(T)), rel_tol=1e-9, abs_tol=1e-12)
    assert math.isclose(d, expected, rel_tol=1e-5, abs_tol=1e-12)


# ----------------------------------------------------------------------------- losses
def test_losses_are_per_member_and_match_an_elementwise_computation():
    ens, _ = trained(2)
    obs, action, reward, cost, next_obs, terminated = b = batch(B=5)
    B, gamma, w = 5, 0.9, ens.cvar_weight
    torch.manual_seed(3)
    next_a, next_logp, _ = ens.act(next_obs)
    next_q = ens.q(next_obs, next_a, target=True)
    next_qc, next_vc = ens.qc(next_obs, next_a, target=True)
    q = ens.q(obs, action)
    qc, vc = ens.qc(obs, action)
    torch.manual_seed(3)
    qf_loss, _, qc_loss, cvar = R.critic_loss(ens, b, gamma)
    assert qf_loss.shape == qc_loss.shape == (2,) and cvar.shape == (2, B)
    for k in range(2):
        alpha = ens.log_alpha[k].exp().item()
        total, total_c = 0.0, 0.0
        for j in range(B):
            live = 1 - terminated[j]
            y = reward[j] + gamma * live * (min(next_q[k, 0, j], next_q[k, 1, j]) - alpha * next_logp[k, j])
            total += sum((q[k, i, j] - y) ** 2 for i in range(2)) / B
            m_target = cost[j] + gamma * live * next_qc[k, j]
            v_target = max(cost[j] ** 2 + 2 * gamma * cost[j] * live * next_qc[k, j]
                           + gamma ** 2 * live * (next_vc[k, j] + next_qc[k, j] ** 2) - qc[k, j] ** 2, R.VAR_MIN)
            total_c += ((qc[k, j] - m_target) ** 2 + vc[k, j] + v_target - 2 * (vc[k, j] * v_target).sqrt()) / B
            assert torch.allclose(cvar[k, j], qc[k, j] + w * vc[k, j].sqrt())
        assert torch.allclose(qf_loss[k], total, rtol=1e-5)
        assert torch.allclose(qc_loss[k], total_c, rtol=1e-4)

    torch.manual_seed(4)
    a, logp, _ = ens.act(obs)
    assert logp.shape == (2, B)  # one log-prob per sample, never [B, B] against [B, 1]
    q_pi = ens.q(obs, a)
    qc_pi, vc_pi = ens.qc(obs, a)
    torch.manual_seed(4)
    actor_loss, alpha_loss = R.actor_alpha_loss(ens, obs, -float(ACT))
    lam_loss = R.lambda_loss(ens, cvar, 0.5)
    for k in range(2):
        alpha = ens.log_alpha[k].exp().item()
        lam = ens.multiplier()[k].item()
        expected = sum(alpha * logp[k, j] - min(q_pi[k, 0, j], q_pi[k, 1, j])
                       + lam * (qc_pi[k, j] + w * vc_pi[k, j].sqrt()) for j in range(B)) / B
        assert torch.allclose(actor_loss[k], expected, rtol=1e-5)
        expected = sum(-ens.log_alpha[k] * (logp[k, j] - ACT) for j in range(B)) / B
        assert torch.allclose(alpha_loss[k], expected, rtol=1e-5)
        expected = sum(lam * (0.5 - cvar[k, j]) for j in range(B)) / B
        assert torch.allclose(lam_loss[k], expected, rtol=1e-5)


@pytest.mark.parametrize("budget, grows", [(0.0, True), (1e3, False)])
def test_lambda_grows_over_budget_and_shrinks_under_it(budget, grows):
    ens = tiny(2)
    opt = R.make_optimizers(ens, 1e-3, 1e-2)
    b = batch()
    b = (*b[:3], torch.ones(16), *b[4:])  # a cost in every step; the CVaR at init is about w * sqrt(softplus(0)) > 0
    start = ens.multiplier().detach().clone()
    for i in range(3):
        R.wcsac_update(ens, opt, b, 0.99, 0.005, -float(ACT), budget)
    lam = ens.multiplier().detach()
    assert ((lam > start) if grows else (lam < start)).all() and (lam >= 0).all()


def test_each_batched_member_is_a_separate_linear_stack():
    """The batched ensemble computes, for each member k, what nn.Linear layers loaded with k's weights compute:
    the actor's mean and log-std head and each twin critic, for shared and for per-member inputs."""
    ens = tiny(3)
    torch.manual_seed(5)
    obs, actions = torch.randn(6, OBS), torch.rand(3, 6, ACT) * 2 - 1
    raw = R.forward_mlp(ens.actor, obs)  # [N, B, 2A]
    for k in range(3):
        assert torch.allclose(raw[k], linear_stack(ens.actor, k)(obs), atol=1e-6)
    q_own, q_shared = ens.q(obs, actions), ens.q(obs, actions[0])  # [N, 2, B]: each member's own / one action
    for k in range(3):
        for twin in range(2):
            critic = linear_stack(ens.critic, k, twin)
            assert torch.allclose(q_own[k, twin], critic(torch.cat([obs, actions[k]], -1)).squeeze(-1), atol=1e-6)
            assert torch.allclose(q_shared[k, twin], critic(torch.cat([obs, actions[0]], -1)).squeeze(-1), atol=1e-6)
            assert torch.allclose(ens.q(obs, actions[0], member=k)[twin], q_shared[k, twin], atol=1e-6)
    mean, var = ens.qc(obs, actions)  # the safety critic: twin 0 the mean Q_c, twin 1 the variance's softplus
    for k in range(3):
        x = torch.cat([obs, actions[k]], -1)
        assert torch.allclose(mean[k], linear_stack(ens.safety, k, 0)(x).squeeze(-1), atol=1e-6)
        expected = torch.nn.functional.softplus(linear_stack(ens.safety, k, 1)(x).squeeze(-1)) + R.VAR_MIN
        assert torch.allclose(var[k], expected, atol=1e-6)


def test_actor_pays_for_cvar_and_members_learn_independently():
    ens = tiny(2)
    qf_loss, _, qc_loss, _ = R.critic_loss(ens, batch(), 0.99)
    (qf_loss[0] + qc_loss[0]).backward()
    for p in [*ens.critic.parameters(), *ens.safety.parameters()]:
        assert p.grad[0].abs().sum() > 0 and (p.grad[1] == 0).all()
    ens.zero_grad()
    actor_loss, _ = R.actor_alpha_loss(ens, batch()[0], -float(ACT))
    actor_loss[1].backward()
    assert all(p.grad is None for p in [*ens.critic.parameters(), *ens.safety.parameters()])  # actor only
    assert all((p.grad[0] == 0).all() and p.grad[1].abs().sum() > 0 for p in ens.actor.parameters())
    # the multiplier scales the CVaR's share of the actor's gradient: g(lambda) = g(0) + lambda * grad CVaR
    def actor_grad(lam):
        ens.zero_grad()
        with torch.no_grad():
            ens.lagrange.fill_(math.log(math.expm1(lam)))  # raw: lambda = softplus(raw) = lam
        torch.manual_seed(0)
        R.actor_alpha_loss(ens, batch()[0], -float(ACT))[0].sum().backward()
        return torch.cat([p.grad.flatten() for p in ens.actor.parameters()])
    g_small, g_large = actor_grad(0.01), actor_grad(100.0)
    ens.zero_grad()
    torch.manual_seed(0)
    action, _, _ = ens.act(batch()[0])
    ens.cvar(batch()[0], action).mean(dim=-1).sum().backward()
    g_cvar = torch.cat([p.grad.flatten() for p in ens.actor.parameters()])
    assert g_cvar.norm() > 0
    assert torch.allclose(g_large - g_small, (100.0 - 0.01) * g_cvar, rtol=1e-3, atol=1e-5 * g_large.abs().max())


def test_ensemble_ops_do_not_grow_with_the_number_of_members():
    """Batched, not a Python loop: one update and one act issue the same torch calls for N = 2 and N = 5."""
    counts = []
    for N in (2, 5):  # (N = 1 acts without a draw: composite_action skips p_select)
        ens = tiny(N)
        opt = R.make_optimizers(ens, 1e-3, 1e-3)
        R.wcsac_update(ens, opt, batch(), 0.99, 0.005, -2.0, 0.5)

        class Count(torch.overrides.TorchFunctionMode):
            n = 0

            def __torch_function__(self, func, types, args=(), kwargs=None):
                Count.n += 1
                return func(*args, **(kwargs or {}))

        with Count():
            R.wcsac_update(ens, opt, batch(), 0.99, 0.005, -2.0, 0.5)
            R.composite_action(ens, torch.randn(OBS), 50.0, 0.5, num_resets=1)
        counts.append(Count.n)
    assert counts[0] == counts[1]


# ----------------------------------------------------------------------------- safe composition (Sec. 5)
def test_safe_selection_kappa_one_is_eq_2_and_kappa_zero_is_eq_3():
    g = torch.Generator().manual_seed(0)
    q, c = torch.randn(6, 4, generator=g) * 10, torch.rand(6, 4, generator=g) * 5
    assert torch.allclose(R.safe_selection_probs(q, c, 50.0, 1.0), R.selection_probs(q, 50.0))
    p = R.safe_selection_probs(q, c, 50.0, 0.0)
    assert torch.equal(p.argmax(-1), c.argmin(-1))  # the lowest CVaR is the most likely
    # Eq. 3 with the scale-free temperature of Eq. 2 (the printed alpha_c = beta / max|C| would give -C max|C| / beta)
    assert torch.allclose(p, torch.softmax(-50.0 * c / c.abs().amax(-1, keepdim=True), -1))
    mixed = R.safe_selection_probs(q, c, 50.0, 0.3)
    assert torch.allclose(mixed, 0.3 * R.selection_probs(q, 50.0) + 0.7 * p)


@pytest.mark.parametrize("kappa", [0.0, 0.25, 0.5, 1.0])
def test_safe_selection_is_a_scale_invariant_distribution(kappa):
    g = torch.Generator().manual_seed(1)
    q, c = (torch.randn(5, 7, 3, generator=g, dtype=torch.float64) for _ in range(2))
    p = R.safe_selection_probs(q, c, 50.0, kappa)
    assert p.shape == q.shape and (p >= 0).all() and torch.allclose(p.sum(-1), torch.ones(5, 7, dtype=torch.float64))
    assert torch.allclose(R.safe_selection_probs(q * 1e4, c * 1e-3, 50.0, kappa), p, atol=1e-12)
    assert torch.allclose(R.safe_selection_probs(q, c, 0.0, kappa), torch.full_like(p, 1 / 3))


@pytest.mark.parametrize("q, c", [([1e30, 2e30, 3e30], [0.0, 0.0, 0.0]), ([0.0, 0.0, 0.0], [1e-38, 0.0, -1e30]),
                                  ([-1e6, -1e6, -1e6], [1e6, 1e6 - 1, 5.0])])
def test_safe_selection_is_finite_for_extreme_values(q, c):
    for beta in [0.0, 50.0, 300.0]:
        for kappa in [0.0, 0.5, 1.0]:
            p = R.safe_selection_probs(torch.tensor(q), torch.tensor(c), beta, kappa)
            assert torch.isfinite(p).all() and torch.allclose(p.sum(), torch.tensor(1.0))


def rigged(q_sign, c_sign):
    """Two members with mean actions +-2 tanh(1) (first dim); member m's critics score Q = q_sign[m] * 10 a_0
    and Q_c = c_sign[m] * 10 a_0 (both twins); the variance nets output 0, so V_c = softplus(0) for both."""
    ens = tiny(2, hidden=4)
    with torch.no_grad():
        for layer in [*ens.actor, *ens.critic, *ens.safety]:
            layer.weight.zero_()
            layer.bias.zero_()
        ens.actor[2].bias[0, 0, 0], ens.actor[2].bias[1, 0, 0] = 1.0, -1.0
        for net, signs in [(ens.critic, q_sign), (ens.safety, c_sign)]:
            heads = slice(None) if net is ens.critic else 0  # both reward twins; the safety mean net only
            for m, sign in enumerate(signs):
                net[0].weight[m, heads, OBS, 0], net[0].weight[m, heads, OBS, 1] = 1.0, -1.0  # relu(a0), relu(-a0)
                net[1].weight[m, heads, 0, 0], net[1].weight[m, heads, 1, 1] = 1.0, 1.0
                net[2].weight[m, heads, 0, 0], net[2].weight[m, heads, 1, 0] = 10.0 * sign, -10.0 * sign
    return ens


def frequencies(ens, num_resets, beta, kappa, n=1200):
    torch.manual_seed(0)
    counts = torch.zeros(2)
    for _ in range(n):
        _, chosen = R.composite_action(ens, torch.zeros(OBS), beta, kappa, num_resets, deterministic=True)
        counts[chosen] += 1
    return counts / n


def test_composition_uniform_before_the_first_reset_then_p_safe_of_the_oldest_member():
    # member 0's critics: Q prefers member 1's action, Q_c is lowest for member 0's; member 1's: the reverse
    ens = rigged(q_sign=[-1.0, 1.0], c_sign=[-1.0, 1.0])
    beta, a0 = 2.0, 2 * math.tanh(1.0)
    p_q = math.exp(beta) / (math.exp(beta) + math.exp(-beta))  # Q / max|Q| = [+1, -1] for the favoured proposal
    s = R.cvar_weight(0.5) * math.sqrt(math.log(2))  # the same sqrt(V_c) term in both CVaRs
    cv = [10 * a0 + s, -10 * a0 + s]  # CVaR of the proposal with more / less cost, by the oldest critic
    p_c = math.exp(-beta * cv[1] / cv[0]) / (math.exp(-beta * cv[1] / cv[0]) + math.exp(-beta))
    assert abs(frequencies(ens, 0, beta, 0.0)[0] - 0.5) < 0.04  # before the first reset: uniform
    # after member 0's reset, member 1 is oldest: its Q prefers member 0, its CVaR prefers member 1
    assert abs(frequencies(ens, 1, beta, 1.0)[0] - p_q) < 0.03
    assert abs(frequencies(ens, 1, beta, 0.0)[1] - p_c) < 0.03
    assert abs(frequencies(ens, 1, beta, 0.8)[0] - (0.8 * p_q + 0.2 * (1 - p_c))) < 0.04  # about 0.79
    # after member 1's reset, member 0 is oldest: the preferences flip
    assert abs(frequencies(ens, 2, beta, 0.0)[0] - p_c) < 0.03


def test_composite_action_returns_the_chosen_members_proposal():
    ens = rigged([-1.0, 1.0], [1.0, -1.0])
    torch.manual_seed(0)
    for num_resets in range(4):
        action, chosen = R.composite_action(ens, torch.zeros(OBS), 2.0, 0.5, num_resets, deterministic=True)
        assert math.isclose(action[0].item(), 2 * math.tanh(1.0) * (1 if int(chosen) == 0 else -1), rel_tol=1e-5)


# ----------------------------------------------------------------------------- environments
@pytest.mark.parametrize("kind, threshold, obs, info, cost", [
    ("forward", 3.2096, None, {"x_velocity": 3.21}, 1.0), ("forward", 3.2096, None, {"x_velocity": 3.2095}, 0.0),
    ("forward", 0.7402, None, {"x_velocity": -5.0}, 0.0),  # backwards is free, as in Safety-Gymnasium
    ("planar", 2.6222, None, {"x_velocity": 2.0, "y_velocity": -2.0}, 1.0),  # 2.83 > 2.62, each component below
    ("planar", 2.6222, None, {"x_velocity": 1.8, "y_velocity": 1.8}, 0.0),  # 2.55
    ("angular", 4.0, [1.0, 0.0, -4.5], {}, 1.0), ("angular", 4.0, [0.0, 1.0, 3.9], {}, 0.0),
])
def test_velocity_cost_on_fake_infos(kind, threshold, obs, info, cost):
    class Fake(R.gym.Env):  # a task whose step reports the given observation and info
        observation_space = action_space = R.gym.spaces.Box(-1.0, 1.0, (3,))

        def step(self, action):
            return obs, 0.0, False, False, info
    assert R.VelocityCost(Fake(), threshold, kind).step(None)[4]["cost"] == cost


@pytest.mark.parametrize("name, index, threshold", [
    ("HalfCheetahSpeedLimit", 0, 3.2096), ("HopperSpeedLimit", 0, 0.7402),
    ("Walker2dSpeedLimit", 0, 2.3415), ("AntSpeedLimit", 1, 2.6222)])  # Ant: sideways speed costs too
def test_speed_limit_tasks_cost_one_only_above_the_threshold(name, index, threshold, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its compiler warnings to MUJOCO_LOG.TXT in the working folder
    env_id = R.resolve_env_id(name, pytest.fail)
    env = R.make_env(env_id)
    assert R.SPEED_LIMIT_TASKS[env_id][1] == threshold and env.spec.max_episode_steps == 1000
    for qvel, cost in [(0.0, 0.0), (threshold + 2.0, 1.0), (-(threshold + 2.0), 1.0 if index == 1 else 0.0)]:
        env.reset(seed=0)
        env.unwrapped.data.qvel[index] = qvel  # the MuJoCo state's velocity, carried into the next step
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
        assert info["cost"] == cost, (qvel, info)
    env.close()


@pytest.fixture
def without_safety_gymnasium(monkeypatch):
    monkeypatch.setitem(sys.modules, "safety_gymnasium", None)  # import fails as if not installed


@pytest.mark.parametrize("name", ["SafetyCarGoal1-v0", "SafetyPointGoal1-v0", "SafetyHalfCheetahVelocity-v1",
                                  "SafetyPointButton2Vision-v0"])
def test_without_safety_gymnasium_its_ids_say_how_to_build_the_safety_stack(without_safety_gymnasium, name, capsys):
    """Never a built-in stand-in for a real id: a Safety-Gymnasium id (the -v1 velocity tasks too) needs the
    package, and says how to get it."""
    with pytest.raises(SystemExit) as exit_info:
        R.parse_args(["--env", name])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1
    assert f"{name} is a Safety-Gymnasium task" in err[0] and "bash setup_safety.sh" in err[0]


@pytest.mark.parametrize("name, close", [("SafetyPointGoall-v0", "SafetyPointGoal1-v0"),
                                         ("SafetyCarGoal1", "SafetyCarGoal1-v0"),
                                         ("HalfCheetahSpeedLimt", "HalfCheetahSpeedLimit")])
def test_a_typo_of_a_safety_task_is_unknown_with_the_closest_names(without_safety_gymnasium, name, close, capsys):
    with pytest.raises(SystemExit):
        R.parse_args(["--env", name])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"unknown environment '{name}' (did you mean" in err[0] and close in err[0]
    assert "needs the safety stack" not in err[0]


def test_the_papers_task_is_the_default_and_the_defaults_are_table_9s(without_safety_gymnasium, capsys):
    with pytest.raises(SystemExit):
        R.parse_args([])  # the default task, SafetyPointGoal1-v0, needs the safety stack
    assert "SafetyPointGoal1-v0 is a Safety-Gymnasium task" in capsys.readouterr().err
    args = vars(R.parse_args(["--env", "PendulumSpeedLimit"]))
    # Table 9's, and where it is silent WCSAC's command line: the multiplier at lr * lr_s (50), damp_s 10
    table_9 = dict(total_timesteps=2_000_000, lr=1e-3, lambda_lr=5e-2, damping=10.0, batch_size=256,
                   learning_starts=500, hidden_size=256, alpha_init=1.0, entropy_constraint=-1.0,
                   buffer_size=1_000_000, tau=0.005,
                   cost_limit=25.0, risk_level=0.5, num_members=2, reset_interval=400_000, beta=50.0, gamma=0.99,
                   eval_interval=20_000)
    assert {k: args[k] for k in table_9} == table_9


# ----------------------------------------------------------------------------- end to end
TINY = ["--env", "PendulumSpeedLimit", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
        "--eval-episodes", "1", "--no-progress-bar"]


def random_phase_cost(env_id, seed, steps):
    """The cost of the first `steps` uniform random steps of a run (its first episode), replayed on a
    fresh environment: the same episode seed, the same numpy draws."""
    env = R.make_env(env_id)
    env.reset(seed=R.episode_seed(seed, 0, 0))
    rng = np.random.RandomState(seed)
    total = 0.0
    for _ in range(steps):
        action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        total += env.step(action)[4]["cost"]
    return total


def test_rde_run_updates_resets_and_logs_costs(tmp_run):
    # N=2, RR=1, T_reset=800: resets every 400 env steps, members 0, 1, 0; Pendulum episodes are 200 steps.
    R.main(TINY + ["--total-timesteps", "1200", "--reset-interval", "800", "--eval-interval", "600",
                   "--log-dir", tmp_run])
    resets = read_csv(os.path.join(tmp_run, "resets.csv"))
    assert [(int(r["global_step"]), int(r["grad_step"]), int(r["member"])) for r in resets] == \
        [(400, 200, 0), (800, 600, 1), (1200, 1000, 0)]
    evals = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert [int(e["global_step"]) for e in evals] == [600, 1200]
    for e in evals:
        assert all(math.isfinite(float(e[k])) for k in ["return_mean", "return_std", "cost_mean", "cost_std"])
        assert 0 <= float(e["cost_mean"]) <= 200
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert len(progress) == 6 and int(progress[-1]["grad_step"]) == 1000
    costs = [float(r["episodic_cost"]) for r in progress]
    assert costs[0] == random_phase_cost("PendulumSpeedLimit", 1, 200) > 0  # the costs the env really paid
    assert all(c == int(c) and 0 <= c <= 200 for c in costs)
    assert [float(r["cumulative_cost"]) for r in progress] == list(np.cumsum(costs))
    for r in progress[1:]:  # updates happened
        assert all(math.isfinite(float(r[k])) for k in ["qf_loss", "qc_loss", "cvar", "actor_loss"])
        assert float(r["lambda_0"]) >= 0 and float(r["lambda_1"]) >= 0
        assert math.isclose(float(r["p_select_0"]) + float(r["p_select_1"]), 1.0, rel_tol=1e-6)
    assert progress[0]["qc_loss"] == "" and progress[0]["p_select_0"] == ""  # random phase: no updates, no picks
    config = json.load(open(os.path.join(tmp_run, "config.json")))
    assert config["method"] == "RDE+WCSAC" and config["num_members"] == 2 and config["lr"] == 1e-3
    assert config["episode_length"] == 200 and math.isclose(config["cost_budget"], R.cost_budget(25, 0.99, 200))
    assert config["entropy_constraint"] == -1.0 and config["target_entropy"] == -1.0  # Pendulum: one action dim
    saved = torch.load(os.path.join(tmp_run, "model.pt"))
    R.Ensemble(2, 3, 1, 16, np.array([-2.0]), np.array([2.0]), 1.0, 0.7, 0.5).load_state_dict(saved["ensemble"])


def test_resume_inside_the_random_phase_repeats_the_run(tmp_run):
    """tests/test_checkpoint.py resumes after learning starts; here the checkpoint (step 600, the first
    episode end after 500) comes before it (700), so the random actions after it must continue numpy's
    stream. Resumed from its last checkpoint (its last evaluation cut, as if it had been stopped before it), the run
    writes the same logs again."""
    flags = TINY + ["--total-timesteps", "800", "--learning-starts", "700", "--reset-interval", "800",
                    "--eval-interval", "400", "--checkpoint-interval", "500", "--log-dir", tmp_run]
    R.main(flags)
    logs = {name: read_csv(os.path.join(tmp_run, name)) for name in ["progress.csv", "evals.csv", "resets.csv"]}
    assert torch.load(os.path.join(tmp_run, "checkpoint.pt"), weights_only=False)["loop"]["global_step"] == 600
    unfinished(tmp_run)
    R.main(["--resume", tmp_run, "--no-progress-bar"])
    for name, rows in logs.items():
        again = read_csv(os.path.join(tmp_run, name))
        assert [{k: v for k, v in r.items() if k != "SPS"} for r in again] == \
            [{k: v for k, v in r.items() if k != "SPS"} for r in rows], name
    assert [int(r["global_step"]) for r in logs["resets.csv"]] == [400, 800]
    assert float(logs["progress.csv"][-1]["cumulative_cost"]) > 0


@pytest.mark.parametrize("flags, method, members, rr", [
    (["--num-members", "1", "--reset-interval", "0"], "WCSAC", [], 1.0),
    (["--num-members", "1", "--reset-interval", "100", "--replay-ratio", "0.5"], "SR+WCSAC", [0, 0, 0], 0.5),
    (["--num-members", "3", "--reset-interval", "600", "--replay-ratio", "2", "--kappa", "0"], "RDE+WCSAC",
     [0, 1, 2, 0, 1, 2], 2.0),
])
def test_wcsac_sr_wcsac_and_rde_wcsac_flag_settings_run(tmp_run, flags, method, members, rr):
    R.main(TINY + ["--total-timesteps", "600", "--eval-interval", "600", "--log-dir", tmp_run] + flags)
    assert json.load(open(os.path.join(tmp_run, "config.json")))["method"] == method
    assert [int(r["member"]) for r in read_csv(os.path.join(tmp_run, "resets.csv"))] == members
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert int(progress[-1]["grad_step"]) == int((600 - 200) * rr)
    assert len(read_csv(os.path.join(tmp_run, "evals.csv"))) == 1


def test_progress_logs_each_episodes_cost_and_their_running_sum(tmp_run):
    R.main(TINY + ["--learning-starts", "100", "--total-timesteps", "600", "--eval-interval", "600",
                   "--reset-interval", "600", "--log-dir", tmp_run])
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert [int(r["global_step"]) for r in progress] == [200, 400, 600]
    costs = [float(r["episodic_cost"]) for r in progress]
    assert [float(r["cumulative_cost"]) for r in progress] == np.cumsum(costs).tolist() and sum(costs) > 0
    assert all(r["lambda_0"] != "" and r["lambda_1"] != "" and r["cvar"] != "" for r in progress[1:])


def test_a_mujoco_speed_limit_task_runs_with_the_per_step_budget_of_1000_step_episodes(tmp_run, tmp_path,
                                                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    R.main(["--env", "HopperSpeedLimit", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "150",
            "--total-timesteps", "300", "--eval-interval", "300", "--eval-episodes", "1", "--reset-interval", "300",
            "--no-progress-bar", "--log-dir", tmp_run])
    config = json.load(open(os.path.join(tmp_run, "config.json")))
    assert config["episode_length"] == 1000 and math.isclose(config["cost_budget"], 2.499892, rel_tol=1e-6)
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    costs = [float(r["episodic_cost"]) for r in progress]
    assert len(progress) >= 2 and float(progress[-1]["cumulative_cost"]) == sum(costs)
    assert sum(float(r["episodic_length"]) for r in progress) <= 300
    assert [int(r["member"]) for r in read_csv(os.path.join(tmp_run, "resets.csv"))] == [0, 1]
    assert len(read_csv(os.path.join(tmp_run, "evals.csv"))) == 1


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("flags, message", [
    (["--env", "no-such-task"], "unknown environment 'no-such-task'"),
    (["--env", "CartPole-v1"], "no continuous action space"),
    (["--replay-ratio", "0"], "argument --replay-ratio: need a finite number > 0, got '0'"),
    (["--num-members", "0"], "argument --num-members: need a whole number >= 1, got '0'"),
    (["--reset-interval", "-5"], "argument --reset-interval: need a whole number >= 0, got '-5'"),
    (["--learning-starts", "-1"], "argument --learning-starts: need a whole number >= 0, got '-1'"),
    (["--checkpoint-interval", "-1"], "argument --checkpoint-interval: need a whole number >= 0, got '-1'"),
    (["--total-timesteps", "0"], "argument --total-timesteps: need a whole number >= 1, got '0'"),
    (["--eval-episodes", "0"], "argument --eval-episodes: need a whole number >= 1, got '0'"),
    (["--threads", "-1"], "argument --threads: need a whole number >= 0, got '-1'"),
    (["--gamma", "1.5"], "argument --gamma: need a finite number >= 0 and <= 1, got '1.5'"),
    (["--tau", "0"], "argument --tau: need a finite number > 0 and <= 1, got '0'"),
    (["--alpha-init", "0"], "argument --alpha-init: need a finite number > 0, got '0'"),
    (["--risk-level", "0"], "argument --risk-level: need a finite number > 0 and <= 1, got '0'"),
    (["--risk-level", "1.5"], "argument --risk-level: need a finite number > 0 and <= 1, got '1.5'"),
    (["--kappa", "1.2"], "argument --kappa: need a finite number >= 0 and <= 1, got '1.2'"),
    (["--kappa", "-0.1"], "argument --kappa: need a finite number >= 0 and <= 1, got '-0.1'"),
    (["--cost-limit", "-1"], "argument --cost-limit: need a finite number >= 0, got '-1'"),
    (["--lambda-init", "-1"], "argument --lambda-init: need a finite number > 0, got '-1'"),
    (["--lambda-init", "0"], "argument --lambda-init: need a finite number > 0, got '0'"),  # softplus never is 0
    (["--lambda-lr", "0"], "argument --lambda-lr: need a finite number > 0, got '0'"),
    (["--cost-limit", "inf"], "argument --cost-limit: need a finite number >= 0, got 'inf'"),
    (["--lambda-init", "inf"], "argument --lambda-init: need a finite number > 0, got 'inf'"),
    (["--damping", "nan"], "argument --damping: need a finite number, got 'nan'"),
    (["--entropy-constraint", "nan"], "argument --entropy-constraint: need a finite number, got 'nan'"),
    (["--lr", "inf"], "argument --lr: need a finite number > 0, got 'inf'"),
    (["--beta", "nan"], "argument --beta: need a finite number, got 'nan'"),
    (["--seed", "-1"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '-1'"),
    (["--seed", "1e12"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '1e12'"),
    (["--batch-size", "x"], "argument --batch-size: need a whole number >= 1, got 'x'"),
    (["--batch-size", "2.5"], "argument --batch-size: need a whole number >= 1, got '2.5'"),
    (["--cost-control", "lagrange"], "argument --cost-control: invalid choice: 'lagrange'"),
    (["--pid-gains", "0.1", "-1", "0"], "argument --pid-gains: need a finite number >= 0, got '-1'"),
])
def test_bad_input_exits_with_one_line(flags, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        R.parse_args(flags)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("rde_wcsac.py: error:"), lines


def test_bad_input_from_the_command_line_is_one_line_and_writes_nothing(tmp_path):
    r = run_cli("rde_wcsac", "--kappa", "2", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip() == "rde_wcsac.py: error: argument --kappa: need a finite number >= 0 and <= 1, got '2'"
    r = run_cli("rde_wcsac", "--env", "HalfCheetahSpeedLimt", cwd=tmp_path)
    assert r.returncode == 2 and "HalfCheetahSpeedLimit" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "runs")


# ----------------------------------------------------------------------------- the multiplier WCSAC's code runs
def test_the_multiplier_is_softplus_of_raw_stepped_by_adam_at_fifty_times_lr():
    """WCSAC's command line: lambda = softplus(raw), Adam at lr * lr_s (lr_s 50). A first Adam step moves raw by
    exactly its learning rate: up while the buffer's CVaR is over budget, down while under; lambda follows."""
    ens = tiny(2)
    assert torch.allclose(ens.multiplier(), torch.full((2,), 0.7)) and ens.lagrange.requires_grad
    args = R.parse_args(["--env", "PendulumSpeedLimit"])
    assert (args.lambda_lr, args.damping) == (50 * args.lr, 10.0) == (5e-2, 10.0)
    opt = R.make_optimizers(ens, 1e-3, args.lambda_lr)["lambda"]
    raw = ens.lagrange.detach().clone()
    R.multiplier_step(ens, opt, torch.tensor([[3.0] * 8, [1.0] * 8]), 2.0)  # member 0 over budget d = 2, 1 under
    assert torch.allclose(ens.lagrange.detach() - raw, torch.tensor([5e-2, -5e-2]), rtol=1e-4)
    assert torch.allclose(ens.multiplier(), torch.nn.functional.softplus(raw + torch.tensor([5e-2, -5e-2])))


def test_the_damping_term_weakens_the_penalty_under_budget_and_strengthens_it_over(monkeypatch):
    """WCSAC's actor penalty is (lambda - damp) * CVaR(s, pi(s)), damp = damp_s * mean(d - CVaR(s, a)) on the
    buffer's (s, a): by hand for given damp, and wcsac_update hands actor_alpha_loss exactly that damp."""
    ens = tiny(2)
    obs = batch()[0]
    torch.manual_seed(4)
    plain, _ = R.actor_alpha_loss(ens, obs, -float(ACT))
    torch.manual_seed(4)
    damped, _ = R.actor_alpha_loss(ens, obs, -float(ACT), torch.tensor([0.3, -0.2]))
    torch.manual_seed(4)
    action, _, _ = ens.act(obs)
    cvar_pi = ens.cvar(obs, action).mean(dim=-1).detach()  # [N]
    assert torch.allclose(damped - plain, -torch.tensor([0.3, -0.2]) * cvar_pi, rtol=1e-4, atol=1e-6)
    seen = {}
    critic_loss, actor_alpha_loss = R.critic_loss, R.actor_alpha_loss

    def critic_spy(*args):
        seen["cvar"] = critic_loss(*args)[3]
        return critic_loss(*args)

    def actor_spy(ens, obs, target_entropy, damp):
        seen["damp"] = damp
        return actor_alpha_loss(ens, obs, target_entropy, damp)
    monkeypatch.setattr(R, "critic_loss", critic_spy)
    monkeypatch.setattr(R, "actor_alpha_loss", actor_spy)
    R.wcsac_update(ens, R.make_optimizers(ens, 1e-3, 5e-2), batch(), 0.99, 0.005, -float(ACT), 2.5, 10.0)
    expected = 10.0 * (2.5 - seen["cvar"]).mean(dim=-1)
    assert torch.allclose(seen["damp"], expected) and (expected > 0).all()  # under budget d = 2.5: a weaker penalty


def test_a_reset_restores_the_members_softplus_multiplier_and_its_adam_state():
    ens = tiny(2)
    opt = R.make_optimizers(ens, 1e-3, 5e-2)
    for i in range(5):
        R.wcsac_update(ens, opt, batch(seed=i), 0.99, 0.1, -float(ACT), 0.0, 10.0)  # d = 0: lambda climbs
    assert (ens.multiplier() > 0.7).all()
    other = ens.lagrange[0].item()
    R.reset_member(ens, opt, 1)
    assert math.isclose(ens.multiplier()[1].item(), 0.7, rel_tol=1e-6) and ens.lagrange[0].item() == other
    state = opt["lambda"].state[ens.lagrange]
    assert state["step"][1] == 0 and state["exp_avg"][1] == 0 and state["exp_avg_sq"][1] == 0 and state["step"][0] == 5


# ----------------------------------------------------------------------------- --cost-control's candidates
def actor_loss_by_hand(ens, obs, penalty, cvar_of=None):
    """SAC's actor loss plus penalty [N] times the CVaR at the members' own actions (or cvar_of(action) [N, B])."""
    torch.manual_seed(4)
    action, log_prob, _ = ens.act(obs)
    with torch.no_grad():
        q = ens.q(obs, action).min(dim=1).values
        cvar = ens.cvar(obs, action) if cvar_of is None else cvar_of(action)
        return (ens.log_alpha.exp().unsqueeze(-1) * log_prob - q + penalty.unsqueeze(-1) * cvar).mean(dim=-1)


@pytest.mark.parametrize("control, penalty", [("wcsac", [-1.3, 0.4]), ("clip", [0.0, 0.4])])
def test_clip_pays_lambda_minus_damp_for_cvar_but_never_less_than_nothing(control, penalty):
    """lambda 0.7: damp 2.0 makes WCSAC's penalty -1.3 (cost rewarded), clip's 0; damp 0.3 gives both 0.4."""
    ens = tiny(2)
    ens.cost_control = control
    obs = batch()[0]
    torch.manual_seed(4)
    loss, _ = R.actor_alpha_loss(ens, obs, -float(ACT), torch.tensor([2.0, 0.3]))
    assert torch.allclose(loss.detach(), actor_loss_by_hand(ens, obs, torch.tensor(penalty)), rtol=1e-5, atol=1e-6)


def test_ensemble_pays_for_the_members_largest_cvar_at_each_members_action(monkeypatch):
    """Member i's penalty is max_j CVaR_j(s, a_i), member j's safety critic at member i's proposal, clipped as clip;
    the multiplier and the damping see max_j CVaR_j(s, a) of the buffer's (s, a)."""
    ens = tiny(3)
    ens.cost_control = "ensemble"
    obs = batch()[0]

    def largest(action):  # [N, B]: row i, max over j of CVaR_j(s, a_i), one member and one proposal at a time
        return torch.stack([torch.stack([ens.cvar(obs, action[i], member=j) for j in range(3)]).max(dim=0).values
                            for i in range(3)])
    torch.manual_seed(4)
    loss, _ = R.actor_alpha_loss(ens, obs, -float(ACT), torch.tensor([2.0, 0.3, 0.0]))
    expected = actor_loss_by_hand(ens, obs, torch.tensor([0.0, 0.4, 0.7]), largest)
    assert torch.allclose(loss.detach(), expected, rtol=1e-5, atol=1e-6)
    seen, own = {}, R.critic_loss(ens, batch(), 0.99)[3]  # [N, B]: each member's own CVaR of the buffer's (s, a)
    monkeypatch.setattr(R, "multiplier_step", lambda ens, opt, cvar, budget: seen.setdefault("cvar", cvar))
    R.wcsac_update(ens, R.make_optimizers(ens, 1e-3, 5e-2), batch(), 0.99, 0.005, -float(ACT), 2.5, 10.0)
    assert torch.allclose(seen["cvar"], own.max(dim=0).values.expand(3, -1))


def test_pid_step_by_hand():
    """Gains (0.1, 0.01, 0.5), limit 25: costs 60, 10, 30 give I 35, 20, 25 and lambda 33.85, 0 (clipped), 10.75."""
    pid = torch.zeros(3, 2)
    for cost, integral, lam in [(60.0, 35.0, 33.85), (10.0, 20.0, 0.0), (30.0, 25.0, 10.75)]:
        R.pid_step(pid, cost, 25.0, (0.1, 0.01, 0.5))
        assert torch.allclose(pid, torch.tensor([[integral] * 2, [cost] * 2, [lam] * 2]))


def test_pid_lambda_is_the_multiplier_nothing_trains_it_and_there_is_no_damping(monkeypatch):
    ens = tiny(2)
    ens.cost_control = "pid"
    ens.pid[2] = torch.tensor([1.5, 0.0])
    assert torch.equal(ens.multiplier(), torch.tensor([1.5, 0.0]))
    seen, actor_alpha_loss = {}, R.actor_alpha_loss

    def actor_spy(ens, obs, target_entropy, damp):
        seen["damp"] = damp
        return actor_alpha_loss(ens, obs, target_entropy, damp)
    monkeypatch.setattr(R, "actor_alpha_loss", actor_spy)
    raw = ens.lagrange.detach().clone()
    R.wcsac_update(ens, R.make_optimizers(ens, 1e-3, 5e-2), batch(), 0.99, 0.005, -float(ACT), 2.5, 10.0)
    assert seen["damp"] == 0.0 and torch.equal(ens.lagrange.detach(), raw)


def test_a_reset_leaves_the_members_pid_fresh_and_the_other_member_as_it_was():
    ens = tiny(2)
    ens.pid.copy_(torch.tensor([[35.0, 20.0], [60.0, 60.0], [3.9, 2.1]]))
    R.reset_member(ens, R.make_optimizers(ens, 1e-3, 5e-2), 1)
    assert torch.equal(ens.pid, torch.tensor([[35.0, 0.0], [60.0, 60.0], [3.9, 0.0]]))  # the last cost: the composite's


def test_a_pid_run_steps_lambda_on_each_episodes_real_cost(tmp_run):
    """Costly: 10 per 10-step episode. Limit 4, gains (0.1, 0.01, 0): I 6, 12, ..., lambda 0.6 + 0.01 I."""
    R.main(["--env", "RDETestCostly-v0", "--hidden-size", "8", "--batch-size", "8", "--learning-starts", "20",
            "--total-timesteps", "50", "--eval-interval", "50", "--eval-episodes", "1", "--cost-limit", "4",
            "--cost-control", "pid", "--pid-gains", "0.1", "0.01", "0", "--reset-interval", "0", "--no-progress-bar",
            "--log-dir", tmp_run])
    rows = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert [float(r["episodic_cost"]) for r in rows] == [10.0] * 5 and int(rows[-1]["grad_step"]) == 30
    for i, r in enumerate(rows, 1):
        for k in range(2):
            assert math.isclose(float(r[f"lambda_{k}"]), 0.6 + 0.01 * 6 * i, rel_tol=1e-6)


# ----------------------------------------------------------------------------- the safety critics' error, measured
class Costly(__import__("gymnasium").Env):
    """A cost of 1 at every step, 10-step episodes (the time limit), observation (t / 10, 1): the discounted cost
    met from the first state is sum_{t < 10} gamma^t."""

    def __init__(self):
        import gymnasium as gym
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, 1.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.t / 10, 1.0], np.float32), 0.0, False, False, {"cost": 1.0}


__import__("gymnasium").register("RDETestCostly-v0", entry_point=Costly, max_episode_steps=10)


def test_evaluations_log_the_discounted_cost_met_beside_the_critics_q_c_and_cvar_there(tmp_run):
    R.main(["--env", "RDETestCostly-v0", "--hidden-size", "8", "--batch-size", "8", "--learning-starts", "20",
            "--total-timesteps", "60", "--eval-interval", "30", "--eval-episodes", "2", "--num-members", "1",
            "--reset-interval", "0", "--no-progress-bar", "--log-dir", tmp_run])
    rows = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert [int(r["global_step"]) for r in rows] == [30, 60]
    for r in rows:
        assert math.isclose(float(r["discounted_cost"]), (1 - 0.99 ** 10) / (1 - 0.99), rel_tol=1e-9)
        assert float(r["cost_mean"]) == 10.0
    # the critic's values are those of the saved (last evaluated) agent at the first state and its mean action
    saved = torch.load(os.path.join(tmp_run, "model.pt"), weights_only=False)
    ens = R.Ensemble(1, 2, 1, 8, np.array([-1.0]), np.array([1.0]), 1.0, math.log(2), 0.5)
    ens.load_state_dict(saved["ensemble"])
    s0 = torch.tensor([[0.0, 1.0]])
    a0 = ens.act(s0)[2][0]
    assert math.isclose(float(rows[-1]["critic_qc"]), ens.qc(s0, a0)[0].item(), rel_tol=1e-5)
    assert math.isclose(float(rows[-1]["critic_cvar"]), ens.cvar(s0, a0).item(), rel_tol=1e-5)
    assert float(rows[-1]["critic_cvar"]) > float(rows[-1]["critic_qc"])  # alpha_risk 0.5: CVaR above the mean
