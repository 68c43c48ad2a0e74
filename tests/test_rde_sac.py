"""rde_sac.py: the SAC ensemble, its resets, the composite agent, end-to-end runs and bad input."""
import json
import math
import os

import numpy as np
import pytest
import torch

from conftest import linear_stack, load, read_csv, run_cli

R = load("rde_sac")
OBS, ACT = 3, 2


def tiny(N, hidden=8, seed=0):
    torch.manual_seed(seed)
    return R.Ensemble(N, OBS, ACT, hidden, np.full(ACT, -2.0), np.full(ACT, 2.0), alpha_init=1.0)


def batch(B=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 4 - 2, torch.randn(B, generator=g),
            torch.randn(B, OBS, generator=g), (torch.rand(B, generator=g) < 0.2).float())


def member_tensors(ens, k):
    """Every tensor of member k: actor, critics, target critics (parameters of the module) and temperature."""
    return {name: p[k].detach().clone() for name, p in ens.named_parameters()}


def trained(N):
    ens = tiny(N)
    opt = R.make_optimizers(ens, 1e-2)
    for i in range(5):
        R.sac_update(ens, opt, batch(seed=i), 0.99, 0.1, -float(ACT))
    return ens, opt


# ----------------------------------------------------------------------------- resets
@pytest.mark.parametrize("N, k", [(1, 0), (2, 0), (2, 1), (3, 1), (3, 2)])
def test_reset_leaves_member_k_exactly_as_freshly_built_and_no_other_member_changes(N, k):
    """How we know a reset of a batched member is a fresh build: every member's parameters are drawn by
    `init_member` alone, so a fresh one-member ensemble built from the same RNG state must equal member k
    after its reset, tensor for tensor, bit for bit (targets and temperature included)."""
    ens, opt = trained(N)
    before = [member_tensors(ens, j) for j in range(N)]
    torch.manual_seed(1234)
    R.reset_member(ens, opt, k)
    torch.manual_seed(1234)
    fresh = member_tensors(R.Ensemble(1, OBS, ACT, 8, np.full(ACT, -2.0), np.full(ACT, 2.0), alpha_init=1.0), 0)
    after = member_tensors(ens, k)
    assert after.keys() == fresh.keys()
    for name in fresh:
        assert torch.equal(after[name], fresh[name]), name
        assert not torch.equal(after[name], before[k][name]), name  # it was re-drawn, not left alone
    for j in range(N):
        if j != k:
            for name, value in member_tensors(ens, j).items():
                assert torch.equal(value, before[j][name]), (j, name)
    # the target critics of member k are copies of its new critics
    for target, source in zip(ens.critic_target.parameters(), ens.critic.parameters()):
        assert torch.equal(target[k], source[k])
    assert math.isclose(ens.log_alpha[k].exp().item(), 1.0)


def test_reset_clears_optimizer_state_of_member_k_only():
    ens, opt = trained(3)
    before = {name: {id(p): {key: v.clone() for key, v in o.state[p].items()} for p in o.state}
              for name, o in opt.items()}
    R.reset_member(ens, opt, 1)
    for name, o in opt.items():
        assert len(o.state) > 0
        for p, state in o.state.items():
            assert state["step"][1] == 0 and (state["exp_avg"][1] == 0).all() and (state["exp_avg_sq"][1] == 0).all()
            for key, value in state.items():
                for j in (0, 2):
                    assert torch.equal(value[j], before[name][id(p)][key][j])


def test_reset_member_goes_on_learning_with_the_optimizer_holding_its_tensors():
    ens, opt = trained(2)
    held = {id(p) for o in opt.values() for p in o.params}
    assert held == {id(p) for p in [*ens.actor.parameters(), *ens.critic.parameters(), ens.log_alpha]}
    R.reset_member(ens, opt, 0)
    old = [p.detach().clone() for p in ens.actor.parameters()]
    R.sac_update(ens, opt, batch(seed=99), 0.99, 0.1, -float(ACT))
    for p, p0 in zip(ens.actor.parameters(), old):
        step = (p[0] - p0[0]).abs()
        moved = step[step > 0]
        assert moved.numel() > 0.5 * step.numel()  # the new weights train
        # a first Adam step (fresh moments and step count) moves every weight by lr
        assert torch.allclose(moved.median(), torch.tensor(1e-2), rtol=1e-3)


# ----------------------------------------------------------------------------- losses
def test_losses_are_per_member_and_match_an_elementwise_computation():
    ens, _ = trained(2)
    obs, action, reward, next_obs, terminated = b = batch(B=5)
    B, gamma = 5, 0.9
    torch.manual_seed(3)
    next_a, next_logp, _ = ens.act(next_obs)
    next_q = ens.q(next_obs, next_a, target=True)
    q = ens.q(obs, action)
    torch.manual_seed(3)
    qf_loss, _ = R.critic_loss(ens, b, gamma)
    assert qf_loss.shape == (2,)
    for k in range(2):
        alpha = ens.log_alpha[k].exp().item()
        total = 0.0
        for i in range(2):
            for j in range(B):
                y = reward[j] + gamma * (1 - terminated[j]) * (min(next_q[k, 0, j], next_q[k, 1, j]) - alpha * next_logp[k, j])
                total += (q[k, i, j] - y) ** 2 / B
        assert torch.allclose(qf_loss[k], total, rtol=1e-5)

    torch.manual_seed(4)
    a, logp, _ = ens.act(obs)
    assert logp.shape == (2, B)  # one log-prob per sample, never [B, B] against [B, 1]
    q_pi = ens.q(obs, a)
    torch.manual_seed(4)
    actor_loss, alpha_loss = R.actor_alpha_loss(ens, obs, -float(ACT))
    for k in range(2):
        alpha = ens.log_alpha[k].exp().item()
        expected = sum(alpha * logp[k, j] - min(q_pi[k, 0, j], q_pi[k, 1, j]) for j in range(B)) / B
        assert torch.allclose(actor_loss[k], expected, rtol=1e-5)
        expected = sum(-ens.log_alpha[k] * (logp[k, j] - ACT) for j in range(B)) / B
        assert torch.allclose(alpha_loss[k], expected, rtol=1e-5)


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    ens = tiny(2)
    obs = torch.randn(6, OBS)
    torch.manual_seed(5)
    action, log_prob, _ = ens.act(obs)
    mean, log_std = R.forward_mlp(ens.actor, obs).chunk(2, -1)
    log_std = -5 + 0.5 * (2 - -5) * (torch.tanh(log_std) + 1)  # the actor's log-std bounds, [-5, 2]
    torch.manual_seed(5)
    x = mean + log_std.exp() * torch.randn_like(mean)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(0.0, 2.0)])
    assert torch.allclose(action, 2.0 * torch.tanh(x), atol=1e-6)
    assert torch.allclose(log_prob, dist.log_prob(action.clamp(-2 + 1e-4, 2 - 1e-4)).sum(-1), atol=2e-2)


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


def test_members_learn_independently_from_the_same_minibatch():
    ens = tiny(2)
    qf_loss, _ = R.critic_loss(ens, batch(), 0.99)
    qf_loss[0].backward()
    for p in ens.critic.parameters():
        assert p.grad[0].abs().sum() > 0 and (p.grad[1] == 0).all()


def test_ensemble_ops_do_not_grow_with_the_number_of_members():
    """Batched, not a Python loop: one update issues the same torch calls for N = 2 and N = 5."""
    counts = []
    for N in (2, 5):  # (N = 1 acts without a draw: composite_action skips p_select)
        ens = tiny(N)
        opt = R.make_optimizers(ens, 1e-3)
        R.sac_update(ens, opt, batch(), 0.99, 0.005, -2.0)

        class Count(torch.overrides.TorchFunctionMode):
            n = 0

            def __torch_function__(self, func, types, args=(), kwargs=None):
                Count.n += 1
                return func(*args, **(kwargs or {}))

        with Count():
            R.sac_update(ens, opt, batch(), 0.99, 0.005, -2.0)
            R.composite_action(ens, torch.randn(OBS), 50.0, num_resets=1)
        counts.append(Count.n)
    assert counts[0] == counts[1]


# ----------------------------------------------------------------------------- composition (Eq. 2)
def rigged(beta_sign_per_member):
    """Two members whose mean actions are +0.76 and -0.76 (first dim) and whose critics score
    Q = sign_m * 10 * a_0: member 1's critic prefers member 0's proposal and vice versa."""
    ens = tiny(2, hidden=4)
    with torch.no_grad():
        for layer in [*ens.actor, *ens.critic]:
            layer.weight.zero_()
            layer.bias.zero_()
        ens.actor[2].bias[0, 0, 0], ens.actor[2].bias[1, 0, 0] = 1.0, -1.0  # mean pre-tanh +-1 (scale 2 -> +-1.52)
        for m, sign in enumerate(beta_sign_per_member):
            ens.critic[0].weight[m, :, OBS, 0], ens.critic[0].weight[m, :, OBS, 1] = 1.0, -1.0  # relu(a0), relu(-a0)
            ens.critic[1].weight[m, :, 0, 0], ens.critic[1].weight[m, :, 1, 1] = 1.0, 1.0
            ens.critic[2].weight[m, :, 0, 0], ens.critic[2].weight[m, :, 1, 0] = 10.0 * sign, -10.0 * sign
    return ens


def frequencies(ens, num_resets, beta, n=3000):
    torch.manual_seed(0)
    counts = torch.zeros(2)
    for _ in range(n):
        _, chosen = R.composite_action(ens, torch.zeros(OBS), beta, num_resets, deterministic=True)
        counts[chosen] += 1
    return counts / n


def test_uniform_before_the_first_reset_then_softmax_of_the_oldest_members_q():
    ens = rigged([-1.0, +1.0])  # member 0's critic prefers member 1's action, member 1's prefers member 0's
    beta = 2.0
    p_strong = math.exp(beta) / (math.exp(beta) + math.exp(-beta))  # q / max|q| = [+1, -1]
    assert abs(frequencies(ens, 0, beta)[0] - 0.5) < 0.04  # before the first reset: uniform
    assert abs(frequencies(ens, 1, beta)[0] - p_strong) < 0.02  # after member 0's reset, member 1 is oldest
    assert abs(frequencies(ens, 2, beta)[1] - p_strong) < 0.02  # after member 1's reset, member 0 is oldest
    assert abs(frequencies(ens, 3, beta)[0] - p_strong) < 0.02
    assert abs(frequencies(ens, 1, 0.0)[0] - 0.5) < 0.04  # beta = 0: uniform


def test_composite_action_returns_the_chosen_members_proposal():
    ens = rigged([-1.0, +1.0])
    torch.manual_seed(0)
    for num_resets in range(4):
        action, chosen = R.composite_action(ens, torch.zeros(OBS), 2.0, num_resets, deterministic=True)
        assert math.isclose(action[0].item(), 2 * math.tanh(1.0) * (1 if int(chosen) == 0 else -1), rel_tol=1e-5)


# ----------------------------------------------------------------------------- environments
@pytest.mark.parametrize("name", ["acrobot-swingup", "cheetah-run", "finger-turn_hard", "fish-swim", "hopper-hop",
                                  "humanoid-run", "quadruped-run", "swimmer-swimmer15", "walker-run"])
def test_the_nine_dmc_tasks_of_table_5_resolve(name):
    assert R.resolve_env_id(name, pytest.fail) == f"dm_control/{name}-v0"


def test_dmc_episodes_end_by_truncation_not_termination():
    env = R.make_env("dm_control/cheetah-run-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (17,) and env.action_space.shape == (6,)
    for t in range(1, 1001):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
    assert truncated and t == 1000


# ----------------------------------------------------------------------------- end to end
TINY = ["--env", "Pendulum-v1", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
        "--eval-episodes", "1", "--no-progress-bar"]


def test_rde_run_updates_and_resets_as_scheduled(tmp_run):
    # N=2, RR=1, T_reset=800: resets every 400 env steps, members 0, 1, 0, 1, 0.
    R.main(TINY + ["--total-timesteps", "2000", "--reset-interval", "800", "--eval-interval", "1000",
                   "--log-dir", tmp_run])
    resets = read_csv(os.path.join(tmp_run, "resets.csv"))
    assert [(int(r["global_step"]), int(r["member"])) for r in resets] == [(400, 0), (800, 1), (1200, 0),
                                                                         (1600, 1), (2000, 0)]
    assert [int(r["grad_step"]) for r in resets] == [200, 600, 1000, 1400, 1800]  # updates from step 201 on
    evals = read_csv(os.path.join(tmp_run, "evals.csv"))
    assert [int(e["global_step"]) for e in evals] == [1000, 2000]
    assert all(math.isfinite(float(e["return_mean"])) for e in evals)
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert len(progress) == 10 and int(progress[-1]["grad_step"]) == 1800
    assert all(math.isfinite(float(r["qf_loss"])) for r in progress[1:])  # updates happened
    p = np.array([[float(r["p_select_0"]), float(r["p_select_1"])] for r in progress[1:]])
    assert np.allclose(p.sum(1), 1.0)
    config = json.load(open(os.path.join(tmp_run, "config.json")))
    assert config["method"] == "RDE+SAC" and config["num_members"] == 2 and config["lr"] == 3e-4


@pytest.mark.parametrize("flags, method, members, rr", [
    (["--num-members", "1", "--reset-interval", "0"], "SAC", [], 1.0),
    (["--num-members", "1", "--reset-interval", "150", "--replay-ratio", "0.5"], "SR+SAC", [0, 0], 0.5),
    (["--num-members", "3", "--reset-interval", "600", "--replay-ratio", "2"], "RDE+SAC", [0, 1, 2, 0, 1, 2, 0], 2.0),
])
def test_sac_sr_sac_and_rde_sac_flag_settings_run(tmp_run, flags, method, members, rr):
    R.main(TINY + ["--total-timesteps", "700", "--eval-interval", "700", "--log-dir", tmp_run] + flags)
    assert json.load(open(os.path.join(tmp_run, "config.json")))["method"] == method
    assert [int(r["member"]) for r in read_csv(os.path.join(tmp_run, "resets.csv"))] == members
    progress = read_csv(os.path.join(tmp_run, "progress.csv"))
    assert int(progress[-1]["grad_step"]) == int((600 - 200) * rr)
    assert len(read_csv(os.path.join(tmp_run, "evals.csv"))) == 1


def test_prime_updates_is_one_burst_when_learning_starts_that_the_schedule_does_not_count(tmp_run, monkeypatch):
    """--prime-updates K (Nikishin et al.'s priming): K extra sac_update calls, all at step learning_starts + 1 on
    the transitions stored so far, before the schedule's first; grad_step, resets and the RR schedule unchanged."""
    calls, update = [], R.sac_update

    def counted(ens, optimizers, batch, *args):
        calls.append(len(batch[0]))
        return update(ens, optimizers, batch, *args)
    monkeypatch.setattr(R, "sac_update", counted)
    sizes = []
    monkeypatch.setattr(R.ReplayBuffer, "sample", lambda rb, n, s=R.ReplayBuffer.sample: sizes.append(rb.size) or
                        s(rb, n))
    R.main(TINY + ["--total-timesteps", "600", "--eval-interval", "600", "--reset-interval", "800",
                   "--num-members", "2", "--prime-updates", "50", "--log-dir", tmp_run])
    assert len(calls) == 50 + 400 and sizes[:51] == [201] * 51 and sizes[51] == 202  # the burst, then RR 1
    assert int(read_csv(os.path.join(tmp_run, "progress.csv"))[-1]["grad_step"]) == 400
    assert [int(r["global_step"]) for r in read_csv(os.path.join(tmp_run, "resets.csv"))] == [400]
    assert json.load(open(os.path.join(tmp_run, "config.json")))["prime_updates"] == 50


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("flags, message", [
    (["--env", "no-such-task"], "unknown environment 'no-such-task'"),
    (["--env", "CartPole-v1"], "no continuous action space"),
    (["--replay-ratio", "0"], "argument --replay-ratio: need a finite number > 0, got '0'"),
    (["--prime-updates", "-1"], "argument --prime-updates: need a whole number >= 0, got '-1'"),
    (["--replay-ratio", "-1"], "argument --replay-ratio: need a finite number > 0, got '-1'"),
    (["--num-members", "0"], "argument --num-members: need a whole number >= 1, got '0'"),
    (["--num-members", "1.5"], "argument --num-members: need a whole number >= 1, got '1.5'"),
    (["--reset-interval", "-5"], "argument --reset-interval: need a whole number >= 0, got '-5'"),
    (["--batch-size", "x"], "argument --batch-size: need a whole number >= 1, got 'x'"),
    (["--seed", "-1"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '-1'"),
    (["--seed", "1e12"], "argument --seed: need a whole number >= 0 and <= 4294967295, got '1e12'"),
    (["--tau", "0"], "argument --tau: need a finite number > 0 and <= 1, got '0'"),
    (["--gamma", "1.5"], "argument --gamma: need a finite number >= 0 and <= 1, got '1.5'"),
    (["--lr", "inf"], "argument --lr: need a finite number > 0, got 'inf'"),
    (["--lr", "1e999"], "argument --lr: need a finite number > 0, got '1e999'"),
    (["--alpha-init", "inf"], "argument --alpha-init: need a finite number > 0, got 'inf'"),
    (["--beta", "nan"], "argument --beta: need a finite number, got 'nan'"),
])
def test_bad_input_exits_with_one_line(tmp_path, flags, message):
    r = run_cli("rde_sac", *flags, cwd=tmp_path)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("rde_sac.py: error:"), r.stderr
    assert "Traceback" not in r.stderr
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.parametrize("name, close", [("humanoid-runn", "humanoid-run"), ("cheetah_run", "cheetah-run"),
                                         ("Pendulum-v2", "Pendulum-v1")])
def test_unknown_env_answers_with_the_closest_names(tmp_path, name, close):
    r = run_cli("rde_sac", "--env", name, cwd=tmp_path)
    line = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in line and f"unknown environment '{name}' (did you mean {close}" in line
    assert len(line) < 400  # the closest names, not the list of every task


@pytest.mark.parametrize("env, lr", [("humanoid-run", 1e-4), ("dm_control/humanoid-run-v0", 1e-4),
                                     ("cheetah-run", 3e-4), ("Pendulum-v1", 3e-4)])
def test_the_learning_rate_default_is_table_4s_for_the_resolved_task(env, lr):
    assert R.parse_args(["--env", env]).lr == lr
