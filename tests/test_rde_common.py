"""The RDE mechanics that every script carries its own copy of (Sec. 3, Eq. 2, Alg. 1).

Each check runs against each script's copy, so a fix made in one script and forgotten in another
fails here. Add a script to SCRIPTS when it lands.
"""
import math

import pytest
import torch

from conftest import load

SCRIPTS = ["rde_sac", "rde_dqn", "rde_wcsac"]


@pytest.fixture(params=SCRIPTS)
def R(request):
    return load(request.param)


# ----------------------------------------------------------------------------- selection_probs (Eq. 2)
def test_selection_probs_is_a_distribution_over_the_last_dim(R):
    q = torch.randn(5, 7, 3)
    p = R.selection_probs(q, 50.0)
    assert p.shape == q.shape
    assert torch.allclose(p.sum(-1), torch.ones(5, 7))
    assert (p >= 0).all()


@pytest.mark.parametrize("scale", [1e-3, 0.5, 7.0, 1e4])
def test_selection_probs_is_invariant_to_the_scale_of_q(R, scale):
    q = torch.tensor([[3.0, -1.0, 2.0], [10.0, 11.0, 12.0]], dtype=torch.float64)
    assert torch.allclose(R.selection_probs(q * scale, 50.0), R.selection_probs(q, 50.0), atol=1e-12)


def test_selection_probs_beta_zero_is_uniform(R):
    q = torch.tensor([100.0, -3.0, 0.5, 42.0])
    assert torch.allclose(R.selection_probs(q, 0.0), torch.full((4,), 0.25))


def test_larger_beta_concentrates_on_the_highest_q(R):
    q = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    best = [R.selection_probs(q, beta)[2].item() for beta in [0.5, 1.0, 5.0, 20.0, 50.0]]
    assert all(a < b for a, b in zip(best, best[1:]))
    assert R.selection_probs(q, 300.0)[2] > 0.999
    assert R.selection_probs(q, 50.0).argmax() == 2


def test_negative_beta_prefers_the_lowest_q(R):
    q = torch.tensor([1.0, 2.0, 3.0])
    p = R.selection_probs(q, -10.0)
    assert p.argmax() == 0 and p[0] > p[1] > p[2]


@pytest.mark.parametrize("q", [[-5.0, -1.0, -3.0], [-1e-4, -2e-4, -3e-4], [-200.0, -100.0, -150.0]])
def test_all_negative_q_keeps_the_order(R, q):
    q = torch.tensor(q)
    p = R.selection_probs(q, 50.0)
    assert torch.isfinite(p).all()
    assert torch.equal(torch.argsort(p), torch.argsort(q))  # highest Q, highest probability


def test_all_zero_q_is_finite_and_uniform(R):
    p = R.selection_probs(torch.zeros(2, 4), 50.0)
    assert torch.isfinite(p).all()
    assert torch.allclose(p, torch.full((2, 4), 0.25))


@pytest.mark.parametrize("q", [[1e6, 1e6 - 1, -1e6], [1e30, 2e30, 3e30], [-1e6, -1e6, -1e6], [1e-30, 0.0, 1e-38]])
def test_extreme_q_gives_no_inf_or_nan(R, q):
    for beta in [0.0, 50.0, -10.0, 300.0]:
        p = R.selection_probs(torch.tensor(q), beta)
        assert torch.isfinite(p).all() and torch.allclose(p.sum(), torch.tensor(1.0))


# ----------------------------------------------------------------------------- schedule (Alg. 1, Sec. 4.1)
def reset_steps(R, total, interval, N, rr):
    """(global_step, member) of every reset, found by stepping the schedule as the loop does."""
    out, done = [], 0
    for step in range(1, total + 1):
        while done < R.num_resets_due(step, interval, N, rr):
            out.append((step, done % N))
            done += 1
    return out


@pytest.mark.parametrize("N, rr, interval, expected_steps", [
    (2, 1.0, 400, [200, 400, 600, 800, 1000]),  # Table 4 shape: T_reset / N env steps apart
    (1, 4.0, 400, [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000]),  # SR+X: T_reset / RR
    (2, 0.5, 100, [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000]),  # fractional replay ratio
    (3, 2.0, 100, [17, 34, 50, 67, 84, 100]),  # 100 / 6 = 16.67 env steps apart (first 6 shown)
    (4, 1.0, 1000, [250, 500, 750, 1000]),
])
def test_reset_order_and_timing(R, N, rr, interval, expected_steps):
    resets = reset_steps(R, 1000, interval, N, rr)
    assert [s for s, _ in resets][:len(expected_steps)] == expected_steps
    assert [m for _, m in resets] == [j % N for j in range(len(resets))]  # members 0, 1, ..., N-1, 0, ...


@pytest.mark.parametrize("N, rr, interval", [(2, 1.0, 400), (3, 2.0, 100), (1, 0.5, 50)])
def test_members_due_names_each_reset_s_member_in_order_as_the_loop_steps(R, N, rr, interval):
    """The loop's call, members_due(steps done, resets done, ...), at every step: the (step, member) of reset_steps."""
    out, done = [], 0
    for step in range(1, 1001):
        for k in R.members_due(step, done, interval, N, rr):
            assert k == R.oldest_member(done, N)  # the member reset is always the oldest
            out.append((step, k))
            done += 1
    assert out == reset_steps(R, 1000, interval, N, rr) and len(out) > 3


def test_reset_interval_zero_means_never(R):
    assert reset_steps(R, 1000, 0, 2, 4.0) == []


@pytest.mark.parametrize("rr, steps, expected", [(1.0, 10, 10), (4.0, 10, 40), (0.5, 10, 5), (0.25, 10, 2),
                                                 (0.1, 10, 1), (1.5, 4, 6)])
def test_updates_per_env_step(R, rr, steps, expected):
    assert R.num_updates_due(100, 100, rr) == 0  # none before learning starts
    assert R.num_updates_due(100 + steps, 100, rr) == expected
    per_step = [R.num_updates_due(100 + t + 1, 100, rr) - R.num_updates_due(100 + t, 100, rr) for t in range(steps)]
    assert max(per_step) - min(per_step) <= 1  # spread evenly, e.g. RR 0.5 = one update every 2 steps


@pytest.mark.parametrize("rr", [1 / 3, 2 / 3, 0.1, 0.7, "1/3"])
def test_any_rational_replay_ratio_is_exact(R, rr):
    """1/3 given as the float 0.333...: 3e5 env steps owe exactly 1e5 gradient steps (not 99,999), and a reset due
    at 6e5 (N = 1, T_reset = 2e5 gradient steps) falls at step 600000, not 600001."""
    from fractions import Fraction
    exact = Fraction(rr) if isinstance(rr, str) else Fraction(rr).limit_denominator(1000)
    rr = float(Fraction(rr)) if isinstance(rr, str) else rr
    for steps in (3, 30, 300_000, 1_000_000):
        assert R.num_updates_due(steps, 0, rr) == math.floor(steps * exact)
    if exact == Fraction(1, 3):
        assert R.num_updates_due(300_000, 0, rr) == 100_000
        assert R.num_resets_due(599_999, 200_000, 1, rr) == 0 and R.num_resets_due(600_000, 200_000, 1, rr) == 1


def test_oldest_member_is_the_one_after_the_last_reset(R):
    N = 3
    resets = reset_steps(R, 1000, 300, N, 1.0)
    for j, (_, member) in enumerate(resets, start=1):
        assert R.oldest_member(j, N) == (member + 1) % N
    assert R.oldest_member(0, N) == 0


# ----------------------------------------------------------------------------- EnsembleAdam
def test_ensemble_adam_matches_torch_adam_per_member(R):
    torch.manual_seed(0)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    refs = [w[k].detach().clone().requires_grad_(True) for k in range(3)]
    opt = R.EnsembleAdam([w], lr=1e-2)
    ref_opts = [torch.optim.Adam([r], lr=1e-2) for r in refs]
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


def test_ensemble_adam_reset_member_is_a_fresh_adam_for_that_member_only(R):
    torch.manual_seed(0)
    w = torch.randn(2, 6, requires_grad=True)
    opt = R.EnsembleAdam([w], lr=1e-2)
    for _ in range(10):
        opt.zero_grad()
        (w.sin().sum()).backward()
        opt.step()
    before = {key: value.clone() for key, value in opt.state[w].items()}
    opt.reset_member(1)
    state = opt.state[w]
    assert state["step"][1] == 0 and (state["exp_avg"][1] == 0).all() and (state["exp_avg_sq"][1] == 0).all()
    for key in before:
        assert torch.equal(state[key][0], before[key][0])
    # The next step of member 1 is a first Adam step: every element moves by lr (up to eps).
    old = w.detach().clone()
    opt.zero_grad()
    (w.sin().sum()).backward()
    opt.step()
    assert torch.allclose((w[1] - old[1]).abs(), torch.full((6,), 1e-2), rtol=1e-4)
    assert not torch.allclose((w[0] - old[0]).abs(), torch.full((6,), 1e-2), rtol=1e-2)


def test_ensemble_adam_state_follows_its_parameters_device_after_a_load(R):
    """A checkpoint is loaded on the CPU; torch's load_state_dict moves Adam's moments to the parameters' device
    but leaves 'step' behind, and a CUDA run's first step after --resume then fails. Loaded into parameters on
    another device (meta: no GPU needed), every state tensor must be on that device."""
    w = torch.randn(2, 3, 4, requires_grad=True)
    opt = R.EnsembleAdam([w], lr=1e-3)
    w.sin().sum().backward()
    opt.step()
    saved = opt.state_dict()
    moved = torch.empty(2, 3, 4, device="meta", requires_grad=True)
    loaded = R.EnsembleAdam([moved], lr=1e-3)
    loaded.load_state_dict(saved)
    state = loaded.state[moved]
    assert set(state) == {"step", "exp_avg", "exp_avg_sq"}
    assert all(value.device == moved.device for value in state.values()), {k: v.device for k, v in state.items()}
    assert state["step"].dtype == torch.float32  # torch.optim.Adam's counts: exact up to 2^24 steps


def test_ensemble_adam_loaded_goes_on_as_the_optimizer_it_was_saved_from(R):
    """A checkpoint's optimizer state is copied into the optimizer's own tensors, which its step works on (views of
    each member's slice, made once): after a load, the next steps are the uninterrupted optimizer's, bit for bit."""
    torch.manual_seed(0)
    w, b = torch.nn.Parameter(torch.randn(2, 3, 4)), torch.nn.Parameter(torch.randn(2, 4))
    copy = [torch.nn.Parameter(x.detach().clone()) for x in (w, b)]
    opt, loaded = R.EnsembleAdam([w, b], lr=1e-2), R.EnsembleAdam(copy, lr=1e-2)

    def steps(o, params, n):
        for _ in range(n):
            o.zero_grad()
            (params[0].sin().sum() + (params[1] ** 2).sum()).backward()
            o.step()
    steps(opt, [w, b], 5)
    opt.reset_member(1, [w])
    saved = copy_of = {k: v.clone() for k, v in opt.state[w].items()}
    with torch.no_grad():
        for x, y in zip(copy, (w, b)):
            x.copy_(y)
    loaded.load_state_dict(opt.state_dict())
    assert all(torch.equal(loaded.state[copy[0]][k], saved[k]) for k in copy_of)
    steps(opt, [w, b], 3)
    steps(loaded, copy, 3)
    assert torch.equal(copy[0], w) and torch.equal(copy[1], b)
    assert loaded.state[copy[0]]["step"].tolist() == [8, 3] and loaded.state[copy[1]]["step"].tolist() == [8, 8]


def test_ensemble_adam_refuses_a_state_of_other_parameters(R):
    opt = R.EnsembleAdam([torch.nn.Parameter(torch.zeros(2, 3))], lr=1e-2)
    with pytest.raises(RuntimeError):  # load_checkpoint's "does not fit the run's config"
        opt.load_state_dict(R.EnsembleAdam([torch.nn.Parameter(torch.zeros(2, 4))], lr=1e-2).state_dict())
    with pytest.raises(ValueError):
        opt.load_state_dict([])


# ----------------------------------------------------------------------------- the copies stay copies
@pytest.mark.parametrize("name", ["Parser", "usage_error", "number", "method_name", "did_you_mean", "EnsembleAdam",
                                  "selection_probs", "draw_member", "num_updates_due", "num_resets_due",
                                  "members_due", "oldest_member", "resumed", "claim_run_dir", "read_checkpoint", "RunLog",
                                  "fit_threads"])
def test_the_shared_pieces_are_the_same_in_every_script(name):
    """The single-file style repeats these in each script; a fix made in one copy must reach the others."""
    import inspect
    sources = {script: inspect.getsource(getattr(load(script), name)) for script in SCRIPTS}
    assert len(set(sources.values())) == 1, f"{name} differs between {', '.join(SCRIPTS)}"


# ----------------------------------------------------------------------------- threads
def test_threads_fit_the_cores_other_processes_leave_free(R, monkeypatch):
    """fit_threads reads /proc/stat's busy ticks less this process's own CPU time: a run starts on one thread; then,
    on 4 cores, 4 threads when the others are idle, 3 beside one busy process, 1 (never 0) when all are taken, and a
    look under a tenth of a second changes nothing."""
    import os
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    monkeypatch.setattr(R, "CORES", 4)  # torch's default here: the cap
    monkeypatch.setattr(os, "sysconf", lambda name: 100)
    set_to, ticks, own_seconds = [], [], []
    monkeypatch.setattr(R.torch, "set_num_threads", set_to.append)
    monkeypatch.setattr(os, "times", lambda: (own_seconds[-1], 0.0))

    class Stat:  # /proc/stat's first line: user nice system idle iowait, from ticks[0] = (total, idle, own)
        def __init__(self, *args):
            total, idle, own = ticks.pop(0)
            own_seconds.append(own)
            self.line = f"cpu {total - idle} 0 0 {idle} 0\n"

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def readline(self):
            return self.line
    monkeypatch.setattr("builtins.open", Stat)
    ticks.append((0, 0, 0.0))
    seen = R.fit_threads()
    assert set_to == [1] and seen == (0, 0, 0.0)
    # (a busy process squeezed to 0.4 of a core by this one's threads still costs a thread)
    for others, own, expected in [(0.0, 1.0, 4), (0.2, 1.0, 4), (0.4, 3.0, 3), (1.0, 1.0, 3), (2.2, 0.5, 2),
                                  (4.0, 0.0, 1)]:
        # one second of wall time on 4 cores: 400 ticks, of which (others + own) * 100 busy
        ticks.append((seen[0] + 400, seen[1] + 400 - round((others + own) * 100), seen[2] + own))
        seen = R.fit_threads(seen)
        assert set_to[-1] == expected, (others, own)
    ticks.append((seen[0] + 20, seen[1], seen[2]))  # 0.05 s of wall time, all busy: too short a look to act on
    assert R.fit_threads(seen) == seen and set_to[-1] == 1


# ----------------------------------------------------------------------------- the shape of the files (STYLE.md)
LINE_TARGETS = {"rde_sac": 750, "rde_dqn": 900, "rde_wcsac": 900}  # STYLE.md's
END_BANNER = "# ----------------------------------------------------------------------------- the same in every script\n"


@pytest.mark.parametrize("script", SCRIPTS)
def test_each_script_reads_as_a_tutorial_within_its_length_target(script):
    """STYLE.md's layout: within its length target, the networks before line 130 and the RDE section before line 350,
    no line over 120 columns, plain public torch (no private torch names, no ctypes), and the shared block at the
    end within 170 lines and the same in every script."""
    import os
    import re
    from conftest import ROOT
    text = open(os.path.join(ROOT, f"{script}.py")).read()
    lines = text.splitlines()
    assert len(lines) <= LINE_TARGETS[script]
    assert max(map(len, lines)) <= 120
    first = {name: next(i for i, line in enumerate(lines, start=1) if re.match(pattern, line))
             for name, pattern in [("networks", r"class Ensemble"), ("rde", r"# RDE")]}
    assert first["networks"] < 130 and first["rde"] < 350, first
    assert not re.search(r"torch\._|\bctypes\b|mallopt", text)
    def end_block(text):
        return text[text.index(END_BANNER):text.index('if __name__ == "__main__":')]
    assert len(end_block(text).splitlines()) <= 170
    assert end_block(text) == end_block(open(os.path.join(ROOT, "rde_sac.py")).read())


# ----------------------------------------------------------------------------- the environments
@pytest.mark.parametrize("script, make_args", [
    ("rde_sac", ("Pendulum-v1",)), ("rde_sac", ("dm_control/cheetah-run-v0",)),
    ("rde_dqn", ("CartPole-v1", "classic")), ("rde_dqn", ("MiniGrid-DoorKey-5x5-v0", "minigrid")),
    ("rde_dqn", ("ALE/Pong-v5", "atari")), ("rde_wcsac", ("PendulumSpeedLimit",)),
    ("rde_wcsac", ("HopperSpeedLimit",))])
def test_gymnasiums_check_env_passes_on_the_environments_the_scripts_build(script, make_args):
    """Every wrapper the scripts put on a task can be recreated from its arguments (RecordConstructorArgs) and keeps
    gymnasium's API. Safety-Gymnasium's own tasks fail check_env's seeding check inside the package (its reset does
    not seed the Env's np_random): test_safety_gymnasium.py pins that."""
    import warnings
    from gymnasium.utils.env_checker import check_env
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its advice (unbounded boxes, a wrapped env): not failures
        env = load(script).make_env(*make_args)
        check_env(env, skip_render_check=True)
        env.close()
