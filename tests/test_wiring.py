"""How main() joins the pieces, in all three scripts, observed through real tiny runs: each test here fails if
one wiring line of main() is wrong (the member reset, the order of evaluation and reset, the terminal flags in
the buffer, what main hands the updates, how often targets move, the evaluation's randomness, the saved model),
and the habits of the command line (run folders kept, one line per usage error, counts written 1e6)."""
import copy
import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from conftest import ROOT, load, read_csv, run_cli

COMMON = ["--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200", "--eval-episodes", "1",
          "--no-progress-bar"]
ENV = {"rde_sac": "Pendulum-v1", "rde_dqn": "CartPole-v1", "rde_wcsac": "PendulumSpeedLimit"}
SCRIPTS = list(ENV)
UPDATE = {"rde_sac": "sac_update", "rde_dqn": "dqn_update", "rde_wcsac": "wcsac_update"}
LEARNING_STAT = {"rde_sac": "qf_loss", "rde_dqn": "q_loss", "rde_wcsac": "qf_loss"}


def tiny(script, *flags):
    return ["--env", ENV[script], *COMMON, *map(str, flags)]


def without_sps(rows):
    return [{k: v for k, v in r.items() if k != "SPS"} for r in rows]


def logs(run_dir, name):
    return read_csv(os.path.join(run_dir, name))


# ----------------------------------------------------------------------------- stand-in tasks
class Countdown(gym.Env):
    """Observation (t / 1000, 1): the step count. Episodes end by the time limit of registration (10 steps; 1000
    for RDETestLong), or, with `terminate_at`, by a true termination at that step. Discrete or continuous (2-dim)
    actions."""

    def __init__(self, terminate_at=None, discrete=False):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2) if discrete else gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.terminate_at, self.t = terminate_at, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, 1.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.t / 1000, 1.0], np.float32), 0.1, self.t == self.terminate_at, False, {}


for kind, terminate_at, limit in [("Truncating", None, 10), ("Terminating", 7, 10), ("Long", None, 1000)]:
    for discrete in (False, True):
        gym.register(f"RDETest{kind}{'Discrete' if discrete else ''}-v0", max_episode_steps=limit,
                     entry_point=lambda terminate_at=terminate_at, discrete=discrete: Countdown(terminate_at, discrete))


def countdown(script, kind):
    return f"RDETest{kind}{'Discrete' if script == 'rde_dqn' else ''}-v0"


def countdown_flags(script, kind, total, *flags):
    """A tiny run of `total` steps on a stand-in task, 20 random steps first, one evaluation at the end."""
    return ["--env", countdown(script, kind), "--hidden-size", "8", "--batch-size", "8", "--learning-starts", "20",
            "--eval-episodes", "1", "--no-progress-bar", "--total-timesteps", str(total), "--eval-interval",
            str(total), *map(str, flags)]


def stored_terminals(script, run_dir):
    """The terminal flag and the next observation's step count of every transition in the final checkpoint's
    replay buffer."""
    buffer = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer"]
    if script == "rde_dqn":  # vectors: slot i holds obs, action, terminal and the next obs
        return buffer["terminal"], buffer["next_frames"][:, 0] * 1000
    data = buffer["data"]  # rows (obs, action, reward[, cost], next_obs, terminated)
    return data[:, -1], data[:, -3] * 1000


# ----------------------------------------------------------------------------- the order of Alg. 1 in a step
@pytest.mark.parametrize("script", SCRIPTS)
def test_an_evaluation_at_a_reset_step_scores_the_agent_before_that_reset(script, tmp_path, monkeypatch):
    """SR+X (one member reset every 400 steps) and X (never reset) are the same run up to and including step
    400: evaluation, checkpoint and model come before the resets of their step, so the score at a reset step is
    the trained agent's; after it, the reset shows. A spy on evaluate records the weights it was handed, since
    on a task this short a fresh agent can score what a trained one does."""
    R = load(script)
    evaluate, evaluated = R.evaluate, {}

    def spy(ens, *args):
        evaluated.setdefault(args[-1], []).append(torch.cat([p.detach().flatten() for p in ens.parameters()]))
        return evaluate(ens, *args)

    monkeypatch.setattr(R, "evaluate", spy)
    base, sr = str(tmp_path / "x"), str(tmp_path / "sr")
    flags = tiny(script, "--total-timesteps", 800, "--eval-interval", 200, "--num-members", 1)
    R.main(flags + ["--reset-interval", "0", "--log-dir", base])
    R.main(flags + ["--reset-interval", "400", "--log-dir", sr])
    assert [int(r["global_step"]) for r in logs(sr, "resets.csv")] == [400, 800] and not logs(base, "resets.csv")
    evals_base, evals_sr = logs(base, "evals.csv"), logs(sr, "evals.csv")
    assert [e["global_step"] for e in evals_sr] == ["200", "400", "600", "800"]
    assert evals_sr[:2] == evals_base[:2]  # up to and including the reset step
    assert sorted(evaluated) == [200, 400, 600, 800] and all(len(v) == 2 for v in evaluated.values())
    for step in (200, 400):  # the agent evaluated at the reset step is the trained one, not the reset one
        assert torch.equal(evaluated[step][0], evaluated[step][1])
    assert not torch.equal(evaluated[600][0], evaluated[600][1])
    progress_base, progress_sr = without_sps(logs(base, "progress.csv")), without_sps(logs(sr, "progress.csv"))
    upto = sum(int(r["global_step"]) <= 400 for r in progress_base)
    assert upto and progress_sr[:upto] == progress_base[:upto]
    stat = LEARNING_STAT[script]
    assert progress_sr[upto][stat] != progress_base[upto][stat]  # the first row after the reset: another agent


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_member_reset_is_the_member_logged(script, tmp_path, monkeypatch):
    R = load(script)
    reset_member, called = R.reset_member, []

    def spy(ens, optimizers, k, *depth):
        called.append(k)
        return reset_member(ens, optimizers, k, *depth)
    monkeypatch.setattr(R, "reset_member", spy)
    run = str(tmp_path / "run")
    R.main(tiny(script, "--total-timesteps", 700, "--eval-interval", 700, "--num-members", 3, "--reset-interval", 600,
                "--log-dir", run))  # N = 3, RR 1: a reset every 200 steps, members 0, 1, 2
    logged = [int(r["member"]) for r in logs(run, "resets.csv")]
    assert called == logged == [0, 1, 2]


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_time_limit_is_stored_as_no_terminal_and_a_termination_as_one(script, tmp_path):
    """Read from the replay buffer that main filled (the final checkpoint's): the time limit of 10 steps never
    marks a transition terminal, a true termination at step 7 always does, and the stored next observation is
    the episode's last, not the next episode's first."""
    R = load(script)
    for kind, total, last in [("Truncating", 40, 10), ("Terminating", 42, 7)]:
        run = str(tmp_path / kind)
        R.main(countdown_flags(script, kind, total, "--checkpoint-interval", total, "--reset-interval", 0,
                               "--log-dir", run))
        terminal, next_t = stored_terminals(script, run)
        assert len(terminal) == total
        ends = torch.isclose(next_t, torch.tensor(float(last)))
        assert int(ends.sum()) == total // last  # every episode's last transition is in the buffer
        if kind == "Truncating":
            assert (terminal == 0).all()
        else:
            assert torch.equal(terminal.bool(), ends)


# ----------------------------------------------------------------------------- what main hands the updates
@pytest.mark.parametrize("script, expected", [("rde_sac", -2.0), ("rde_wcsac", -2.0)])
def test_main_hands_the_update_the_target_entropy_of_the_paper(script, expected, tmp_path, monkeypatch):
    """SAC: -dim(A) (SB3's); WCSAC: Table 9's entropy constraint -1 per action dimension (WCSAC's code). The
    stand-in task has 2 action dimensions."""
    R = load(script)
    update, seen = getattr(R, UPDATE[script]), []

    def spy(ens, optimizers, batch, gamma, tau, target_entropy, *rest):
        seen.append(target_entropy)
        return update(ens, optimizers, batch, gamma, tau, target_entropy, *rest)
    monkeypatch.setattr(R, UPDATE[script], spy)
    run = str(tmp_path / "run")
    R.main(countdown_flags(script, "Truncating", 40, "--log-dir", run))
    assert len(seen) == 20 and set(seen) == {expected}
    if script == "rde_wcsac":
        config = json.load(open(os.path.join(run, "config.json")))
        assert (config["entropy_constraint"], config["target_entropy"]) == (-1.0, -2.0)


def test_the_multiplier_is_driven_by_the_per_step_budget_not_the_episode_limit(tmp_path, monkeypatch):
    R = load("rde_wcsac")
    step, seen = R.multiplier_step, []

    def spy(ens, optimizer, cvar, budget):
        seen.append(budget)
        return step(ens, optimizer, cvar, budget)
    monkeypatch.setattr(R, "multiplier_step", spy)
    run = str(tmp_path / "run")
    R.main(tiny("rde_wcsac", "--total-timesteps", 300, "--eval-interval", 300, "--cost-limit", 25, "--log-dir", run))
    d = R.cost_budget(25.0, 0.99, 200)  # Pendulum's 200-step episodes
    assert 10.8 < d < 10.9 and len(seen) == 100 and all(b == pytest.approx(d) for b in seen)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_target_networks_move_as_the_paper_says(script, tmp_path, monkeypatch):
    """SAC and WCSAC: a Polyak step with tau after every gradient step (Tables 4, 9); DQN: every
    --target-update-interval env steps once learning starts (SB3's period, Tables 7-8)."""
    R = load(script)
    update_targets, taus = R.Ensemble.update_targets, []

    def spy(ens, tau):
        taus.append(tau)
        return update_targets(ens, tau)
    monkeypatch.setattr(R.Ensemble, "update_targets", spy)
    run = str(tmp_path / "run")
    R.main(tiny(script, "--total-timesteps", 700, "--eval-interval", 700, "--tau", 0.25, "--log-dir", run)
           + (["--target-update-interval", "100"] if script == "rde_dqn" else []))
    if script == "rde_dqn":
        assert taus == [0.25] * 5  # steps 300, 400, 500, 600, 700 (learning starts after 200)
    else:
        assert taus == [0.25] * 500  # 500 gradient steps, from step 201 on


# ----------------------------------------------------------------------------- evaluation and the saved model
@pytest.mark.parametrize("script", SCRIPTS)
def test_evaluating_more_or_less_often_leaves_the_training_run_as_it_is(script, tmp_path):
    R = load(script)
    runs = []
    for name, interval, episodes in [("a", 150, 1), ("b", 400, 3)]:
        run = str(tmp_path / name)
        R.main(tiny(script, "--total-timesteps", 800, "--reset-interval", 600, "--eval-interval", interval,
                    "--log-dir", run) + ["--eval-episodes", str(episodes)])
        runs.append(run)
    assert len(logs(runs[0], "evals.csv")) == 6 and len(logs(runs[1], "evals.csv")) == 2
    assert without_sps(logs(runs[0], "progress.csv")) == without_sps(logs(runs[1], "progress.csv"))
    assert logs(runs[0], "resets.csv") == logs(runs[1], "resets.csv")


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_saved_model_is_the_agent_last_evaluated_even_with_a_reset_at_the_last_step(script, tmp_path,
                                                                                       monkeypatch):
    R = load(script)
    evaluate, snapshots = R.evaluate, []

    def spy(ens, *args):
        snapshots.append(copy.deepcopy(ens.state_dict()))
        return evaluate(ens, *args)
    monkeypatch.setattr(R, "evaluate", spy)
    run = str(tmp_path / "run")
    R.main(tiny(script, "--total-timesteps", 600, "--eval-interval", 600, "--reset-interval", 600,
                "--log-dir", run))
    assert [int(r["global_step"]) for r in logs(run, "resets.csv")] == [300, 600]  # a reset at the last step
    saved = torch.load(os.path.join(run, "model.pt"), weights_only=False)
    assert len(snapshots) == 1 and saved["ensemble"].keys() == snapshots[0].keys()
    for name, value in saved["ensemble"].items():
        assert torch.equal(value, snapshots[0][name]), name
    assert saved["config"]["total_timesteps"] == 600


# ----------------------------------------------------------------------------- host syncs
class ScalarReads(TorchDispatchMode):
    """Counts reads of a tensor's value into Python (item(), int(t), float(t)): each is a host sync on CUDA."""

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default:
            self.n += 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_training_step_reads_no_tensor_into_python(script, tmp_path):
    """Two runs that differ by 40 learning steps, with no episode end, row or reset among them: the extra steps
    (act, store, update) read no tensor value into Python, so on CUDA the action's copy is a step's only sync.
    A check that can fail: main's former int(chosen) was one read per step."""
    R = load(script)
    counts = []
    greedy = ["--start-e", 0, "--end-e", 0] if script == "rde_dqn" else []  # every DQN step acts through the ensemble
    for total in (60, 100):  # 1000-step episodes; one evaluation (of 2 steps) at the end of each run
        with ScalarReads() as reads:
            R.main(countdown_flags(script, "Long", total, "--reset-interval", 0, *greedy, "--log-dir",
                                   tmp_path / str(total)))
        counts.append(reads.n)
    assert counts[1] == counts[0]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("threads, omp", [("0", None), ("2", None), ("0", "1")])
def test_the_thread_count_is_fitted_at_the_start_and_every_progress_row_unless_fixed(script, threads, omp, tmp_path,
                                                                                     monkeypatch):
    """--threads N or OMP_NUM_THREADS fix the count; else the run looks at the cores at its start (one thread) and
    again at every progress row, each look handed the one before."""
    R = load(script)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    if omp:
        monkeypatch.setenv("OMP_NUM_THREADS", omp)
    fit, calls, set_to = R.fit_threads, [], []
    monkeypatch.setattr(R, "fit_threads", lambda seen=None: calls.append(seen) or fit(seen))
    monkeypatch.setattr(R.torch, "set_num_threads", set_to.append)
    run = str(tmp_path / "run")
    R.main(tiny(script, "--total-timesteps", 500, "--eval-interval", 500, "--threads", threads, "--log-dir", run))
    rows = len(logs(run, "progress.csv"))
    fixed = int(threads) or int(omp or 0)
    assert rows >= 2 and len(calls) == (0 if fixed else 1 + rows) and calls[:1] == ([] if fixed else [None])
    assert set_to[0] == (fixed or torch.get_num_threads()) and (fixed or set_to[1] == 1)


# ----------------------------------------------------------------------------- a diverged run
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_diverged_run_stops_in_one_line_naming_step_member_and_quantity_and_keeps_its_logs(script, tmp_path):
    """--lr 1e30 blows the networks up within a few updates: the run must stop (exit 1) soon after, in one line
    naming the step, the member and the quantity that is not finite, with its logs and last checkpoint kept."""
    import re
    run = str(tmp_path / "run")
    r = run_cli(script, *tiny(script, "--total-timesteps", 5000, "--eval-interval", 5000, "--checkpoint-interval", 100,
                              "--lr", "1e30", "--log-dir", run))
    line = r.stderr.strip().splitlines()[-1]
    found = re.fullmatch(r"step (\d+): (member \d+'s \w+ \(\S+\)|the action of member \d+) is not finite: the "
                         r"training diverged \(a smaller --lr\?\); its logs and its last checkpoint are kept in (.+)", line)
    assert r.returncode == 1 and found and found.group(3) == run, r.stderr
    assert 200 < int(found.group(1)) < 1000 and "Traceback" not in r.stderr  # learning starts after step 200
    assert logs(run, "progress.csv") and torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)


# ----------------------------------------------------------------------------- the command line
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_folder_holding_another_runs_logs_is_refused(script, tmp_path):
    run = str(tmp_path / "run")
    flags = tiny(script, "--total-timesteps", 250, "--eval-interval", 250, "--log-dir", run)
    load(script).main(flags)
    before = {name: open(os.path.join(run, name), "rb").read() for name in os.listdir(run)}
    r = run_cli(script, *flags)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and f"{run} holds another run's logs" in lines[0]
    assert "--resume" in lines[0] and "--log-dir" in lines[0]
    assert {name: open(os.path.join(run, name), "rb").read() for name in os.listdir(run)} == before
    for name in ["evals.csv", "model.pt"]:  # any one of a run's files is enough to refuse the folder
        only = tmp_path / name.replace(".", "_")
        only.mkdir()
        (only / name).write_bytes(b"the user's")
        r = run_cli(script, *tiny(script, "--total-timesteps", 250, "--log-dir", only))
        assert r.returncode == 2 and f"holds another run's logs ({name})" in r.stderr
        assert os.listdir(only) == [name] and (only / name).read_bytes() == b"the user's"


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_buffer_more_than_the_memory_free_is_refused_in_one_line_before_anything_is_written(script, tmp_path):
    run = str(tmp_path / "run")
    r = run_cli(script, *tiny(script, "--buffer-size", "1e11", "--total-timesteps", "1e11", "--log-dir", run))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(f"{script}.py: error: the replay buffer needs ") and lines[0].endswith(" GiB free")
    assert not os.path.exists(run)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_memory_check_reads_memavailable_and_each_buffer_asks_for_the_bytes_it_allocates(script, tmp_path,
                                                                                           monkeypatch, capsys):
    R, cpu = load(script), torch.device("cpu")
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       24000000 kB\nMemFree:             100 kB\nMemAvailable:       2048 kB\n")
    R.check_memory(2048 * 1024, cpu, str(meminfo))  # just fits
    with pytest.raises(SystemExit) as refused:
        R.check_memory(2048 * 1024 + 1, cpu, str(meminfo))
    assert refused.value.code == 2 and "more than the 0.0 GiB free" in capsys.readouterr().err
    R.check_memory(10**15, cpu, str(tmp_path / "no-meminfo"))  # where there is none (not Linux): not checked
    asked = []
    monkeypatch.setattr(R, "check_memory", lambda nbytes, device: asked.append(nbytes))
    if script == "rde_dqn":  # vectors (stack 1, next frames kept) and Atari's single uint8 frames (stack 4)
        buffers = [R.ReplayBuffer(50, (4,), torch.float32, 1, cpu), R.ReplayBuffer(50, (84, 84), torch.uint8, 4, cpu)]
    else:
        buffers = [R.ReplayBuffer(50, 3, 2, cpu)]
    for rb, nbytes in zip(buffers, asked, strict=True):
        assert nbytes == sum(t.nbytes for t in vars(rb).values() if torch.is_tensor(t)) > 0


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_log_dir_that_cannot_be_a_folder_is_one_line(script, tmp_path):
    (tmp_path / "notes.txt").write_text("a file the user has\n")
    for log_dir in [str(tmp_path / "notes.txt"), "/proc/no-such-run"]:
        r = run_cli(script, *tiny(script, "--total-timesteps", 250, "--log-dir", log_dir), cwd=tmp_path)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and f"cannot use {log_dir} as a run folder" in lines[0], r.stderr
    assert (tmp_path / "notes.txt").read_text() == "a file the user has\n"


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_of_a_run_without_a_checkpoint_says_why(script, tmp_path):
    for interval in [1000, 0]:
        message = f"cannot read {os.path.join(str(tmp_path / str(interval)), 'checkpoint.pt')} (missing)"
        run = str(tmp_path / str(interval))
        load(script).main(tiny(script, "--total-timesteps", 250, "--eval-interval", 250, "--checkpoint-interval",
                               interval, "--log-dir", run))
        r = run_cli(script, "--resume", run)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_counts_may_be_written_1e6_and_env_id_is_cleanrls_name_for_env(script):
    args = load(script).parse_args(["--env-id", ENV[script], "--total-timesteps", "1e3", "--buffer-size", "2_000",
                                    "--replay-ratio", "1/4"])
    assert (args.env, args.total_timesteps, args.buffer_size, args.replay_ratio) == (ENV[script], 1000, 2000, 0.25)


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_start_up_line_has_its_own_line_and_every_reset_prints_one(script, tmp_path, capfd):
    run = str(tmp_path / "run")
    load(script).main([a for a in tiny(script, "--total-timesteps", 500, "--eval-interval", 500, "--reset-interval",
                                       400, "--log-dir", run) if a != "--no-progress-bar"])
    out, err = capfd.readouterr()
    assert err.startswith(f"{json.load(open(os.path.join(run, 'config.json')))['method']} on {ENV[script]} (")
    assert err.splitlines()[0].endswith(f"logging to {run}")  # not glued to the bar
    printed = [line for line in out.splitlines() if "reset member" in line]
    assert printed == [f"step {r['global_step']}: reset member {r['member']}" for r in logs(run, "resets.csv")]
    assert len(printed) == 2
    assert "SPS=" not in err  # the bar's own rate is live; a stale per-episode rate is not shown


@pytest.mark.parametrize("script, method", [("rde_sac", "RDE+SAC (no reset)"), ("rde_dqn", "RDE+DQN (no reset)"),
                                            ("rde_wcsac", "RDE+WCSAC (no reset)")])
def test_an_ensemble_without_resets_is_the_papers_ablation_not_rde(script, method):
    args = load(script).parse_args(["--env", ENV[script], "--num-members", "2", "--reset-interval", "0"])
    assert args.method == method


@pytest.mark.parametrize("script", SCRIPTS)
def test_importing_runs_nothing(script, tmp_path):
    """Importing a script with a command line in sys.argv must not start a run (nothing printed, no folder)."""
    code = f"import sys; sys.path.insert(0, {ROOT!r}); sys.argv = ['x', '--total-timesteps', '5']; import {script}"
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "" and os.listdir(tmp_path) == []
    r = run_cli(script, "--help", cwd=tmp_path)
    assert r.returncode == 0 and "--reset-interval" in r.stdout and "--resume" in r.stdout
