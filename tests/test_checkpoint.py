"""Checkpoints and --resume: a run killed after a checkpoint and resumed writes the same logs as an
uninterrupted run; checkpoints are atomic; bad checkpoints exit with one line; runs are deterministic."""
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import ROOT, load, read_csv, run_cli, run_with_hook, stop_at_the_second_checkpoint, unfinished

# Per script: tiny flags whose episodes end every few hundred steps, with resets and evaluations
# on both sides of the checkpoints (every 400 steps, written at the next episode end).
TINY = {
    "rde_sac": ["--env", "Pendulum-v1", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
                "--eval-episodes", "1", "--eval-interval", "300", "--reset-interval", "500", "--no-progress-bar",
                "--checkpoint-interval", "400"],
    "rde_dqn": ["--env", "CartPole-v1", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
                "--eval-episodes", "1", "--eval-interval", "300", "--reset-interval", "500", "--no-progress-bar",
                "--checkpoint-interval", "400"],
    "rde_wcsac": ["--env", "PendulumSpeedLimit", "--hidden-size", "16", "--batch-size", "32", "--learning-starts",
                  "200", "--eval-episodes", "1", "--eval-interval", "300", "--reset-interval", "500",
                  "--no-progress-bar", "--checkpoint-interval", "400"],
}
TOTAL = 1400
SCRIPTS = list(TINY)
LOGS = ["evals.csv", "resets.csv", "progress.csv"]


def logs(run_dir):
    """The run's logs without the wall-clock column (SPS), which no two runs share."""
    out = {}
    for name in LOGS:
        out[name] = [{k: v for k, v in row.items() if k != "SPS"} for row in read_csv(os.path.join(run_dir, name))]
    return out


def folder_digest(run_dir):
    return {name: hashlib.sha256(open(os.path.join(run_dir, name), "rb").read()).hexdigest()
            for name in sorted(os.listdir(run_dir))}


@pytest.fixture(scope="module", params=SCRIPTS)
def reference(request, tmp_path_factory):
    """An uninterrupted run of each script: (script, run_dir)."""
    script = request.param
    run_dir = str(tmp_path_factory.mktemp(script) / "uninterrupted")
    load(script).main(TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", run_dir])
    return script, run_dir


def test_same_seed_gives_identical_logs(reference, tmp_path):
    script, ref_dir = reference
    load(script).main(TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", str(tmp_path)])
    assert logs(str(tmp_path)) == logs(ref_dir)
    assert len(logs(ref_dir)["resets.csv"]) >= 2 and len(logs(ref_dir)["evals.csv"]) >= 4


def test_run_killed_after_a_checkpoint_resumes_to_the_same_logs(reference, tmp_path):
    script, ref_dir = reference
    run_dir = str(tmp_path / "killed")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, f"{script}.py"), *TINY[script],
                             "--total-timesteps", str(TOTAL), "--log-dir", run_dir],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = os.path.join(run_dir, "checkpoint.pt")
    deadline = time.time() + 240
    while not os.path.exists(checkpoint) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "the run finished before it could be killed"
    at = torch.load(checkpoint, weights_only=False)["loop"]["global_step"]
    assert 400 <= at < TOTAL
    r = run_cli(script, "--resume", run_dir, "--no-progress-bar")
    assert r.returncode == 0, r.stderr
    assert logs(run_dir) == logs(ref_dir)


def test_a_checkpoint_at_a_reset_step_holds_the_agent_before_the_reset_and_resumes_to_the_same_logs(reference,
                                                                                                    tmp_path,
                                                                                                    monkeypatch):
    """A checkpoint is written before the resets of its step (as the evaluation is): the resumed run must do
    those resets first. With a reset at every step (T_reset = 2, N = 2), every checkpoint falls on a reset."""
    script, _ = reference
    R = load(script)
    flags = TINY[script] + ["--total-timesteps", "900", "--reset-interval", "2"]
    whole, stopped, steps = stop_at_the_second_checkpoint(R, flags, tmp_path, monkeypatch)
    state = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)
    assert state["loop"]["global_step"] == steps[0] and state["loop"]["num_resets"] == steps[0] - 1
    R.main(["--resume", stopped, "--no-progress-bar"])
    assert logs(stopped) == logs(whole)
    assert [int(r["global_step"]) for r in read_csv(os.path.join(whole, "resets.csv"))] == list(range(1, 901))


def test_a_checkpoint_inside_the_initial_random_steps_resumes_to_the_same_logs(reference, tmp_path):
    """The random actions before learning starts come from numpy's generator: the checkpoint must carry it."""
    script, _ = reference
    run_dir = str(tmp_path / "random_phase")
    load(script).main(TINY[script] + ["--total-timesteps", "700", "--learning-starts", "650", "--log-dir", run_dir])
    at = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["loop"]["global_step"]
    assert 400 <= at < 650  # the only checkpoint falls among the random steps
    uninterrupted = logs(run_dir)
    unfinished(run_dir)
    load(script).main(["--resume", run_dir, "--no-progress-bar"])  # rewinds to the checkpoint, runs the rest again
    assert logs(run_dir) == uninterrupted


def test_resume_refuses_what_it_cannot_honour_in_one_line_and_leaves_the_folder_as_it_was(reference, tmp_path):
    """--resume re-parses the run's own command line (config.json's argv): a flag given today, a default changed since
    (here: config.json's gamma differs from what the command line now gives), a value edited into config.json and a
    run recorded without its command line (an older version's) are each refused, naming what differs."""
    script, ref_dir = reference
    run_dir = str(tmp_path / "run")
    shutil.copytree(ref_dir, run_dir)
    path = os.path.join(run_dir, "config.json")
    config = json.load(open(path))
    assert config["argv"] == TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", ref_dir]
    for damaged, today, message in [
            (config, ["--total-timesteps", "9000"], "a run goes on with its own settings: leave out --total-timesteps"),
            ({**config, "gamma": 0.98}, [], "its command line now gives gamma 0.99 (config.json: 0.98)"),
            ({**config, "total_timesteps": 5000}, [], f"total_timesteps {TOTAL} (config.json: 5000)"),
            ({k: v for k, v in config.items() if k != "argv"}, [], f"its config.json holds no {script}.py command line"),
            ({**config, "argv": ["--seed", 3]}, [], f"its config.json holds no {script}.py command line")]:
        json.dump(damaged, open(path, "w"))
        before = folder_digest(run_dir)
        r = run_cli(script, "--resume", run_dir, *today)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
        assert folder_digest(run_dir) == before


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_at_the_episodes_end_and_the_resumed_run_writes_the_uninterrupted_logs(
        reference, tmp_path, monkeypatch, signum):
    """SIGTERM (a scheduler's preemption or time limit) or SIGINT (Ctrl-C) mid-episode: the run goes on to the
    episode's end, writes a checkpoint there (the interval's is 400 steps: none due), exits 128 + the signal's number
    with one line naming --resume, and the resumed run's logs are the uninterrupted run's."""
    script, ref_dir = reference
    R, run_dir, calls = load(script), str(tmp_path / "signalled"), []
    due, handler = R.num_updates_due, signal.getsignal(signal.SIGINT)  # (ignored where pytest runs in the background)

    def signalled(*args):  # about step 500: past the first checkpoint, in the middle of an episode
        calls.append(1)
        if len(calls) == 800:
            os.kill(os.getpid(), signum)
        return due(*args)
    monkeypatch.setattr(R, "num_updates_due", signalled)
    with pytest.raises(SystemExit) as stop:
        R.main(TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", run_dir])
    monkeypatch.undo()
    assert stop.value.code == 128 + signum and signal.getsignal(signal.SIGINT) is handler  # restored, as it was
    at = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["loop"]["global_step"]
    episode_ends = [int(r["global_step"]) for r in read_csv(os.path.join(ref_dir, "progress.csv"))]
    assert at in episode_ends and at == int(read_csv(os.path.join(run_dir, "progress.csv"))[-1]["global_step"]) < TOTAL
    R.main(["--resume", run_dir, "--no-progress-bar"])
    assert logs(run_dir) == logs(ref_dir)


@pytest.mark.parametrize("second, code", [(signal.SIGINT, 130), (signal.SIGTERM, 128 + signal.SIGTERM)])
def test_ctrl_c_after_a_signal_stops_the_run_at_once_and_sigterm_twice_at_the_episodes_end(reference, tmp_path,
                                                                                            monkeypatch, second, code):
    """Slurm's SIGTERM can reach a run twice (from Slurm and from the job's shell, which passes it on): still one
    request, checkpointed at the episode's end; a Ctrl-C after it is the user's 'now' (exit 130, no checkpoint)."""
    script, _ = reference
    R, calls, run = load(script), [], tmp_path / "run"
    due = R.num_updates_due

    def signalled_twice(*args):  # before step 400: no checkpoint yet
        calls.append(1)
        if len(calls) in (250, 251):
            os.kill(os.getpid(), signal.SIGTERM if len(calls) == 250 else second)
        return due(*args)
    monkeypatch.setattr(R, "num_updates_due", signalled_twice)
    with pytest.raises(SystemExit) as stop:
        R.main(TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", str(run)])
    assert stop.value.code == code and os.path.exists(run / "checkpoint.pt") == (second == signal.SIGTERM)


def test_sigterm_to_the_command_line_run_is_one_line_and_resumes_to_the_same_logs(tmp_path):
    """As Slurm sends it: kill -TERM to the process, mid-run."""
    ref, run = str(tmp_path / "whole"), str(tmp_path / "run")
    flags = [*TINY["rde_sac"], "--total-timesteps", "1000", "--checkpoint-interval", "0"]
    load("rde_sac").main(flags + ["--log-dir", ref])
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "rde_sac.py"), *flags, "--log-dir", run],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    progress, deadline = os.path.join(run, "progress.csv"), time.time() + 240
    while proc.poll() is None and time.time() < deadline and (
            not os.path.exists(progress) or len(open(progress).readlines()) < 3):  # the header and two episodes
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=240)[1].strip().splitlines()
    assert proc.returncode == 128 + signal.SIGTERM and err[-1].endswith(f"--resume {run} goes on"), err
    assert "stopped by SIGTERM" in err[-1] and "Traceback" not in "".join(err)
    r = run_cli("rde_sac", "--resume", run, "--no-progress-bar")
    assert r.returncode == 0, r.stderr
    assert logs(run) == logs(ref)


def test_resume_of_a_finished_run_says_it_is_complete_and_changes_nothing(reference, tmp_path):
    script, ref_dir = reference
    run_dir = str(tmp_path / "finished")
    shutil.copytree(ref_dir, run_dir)
    before = folder_digest(run_dir)
    r = run_cli(script, "--resume", run_dir, "--no-progress-bar")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"{script}.py: error: --resume {run_dir}: the run is complete, at step {TOTAL}; nothing changed"]
    assert folder_digest(run_dir) == before


def test_a_full_disk_during_a_checkpoint_is_one_line_and_the_one_before_stays_whole(reference, tmp_path,
                                                                                     monkeypatch):
    """ENOSPC while the second checkpoint is written: one line naming the file, exit 2, no partial .tmp left beside
    it; the first checkpoint still loads and the run resumes from it to the uninterrupted run's logs."""
    script, ref_dir = reference
    R = load(script)
    run_dir = str(tmp_path / "full")
    calls = []
    monkeypatch.setattr(R.torch, "save", second_save_fails(calls, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    with pytest.raises(SystemExit) as stop:
        R.main(TINY[script] + ["--total-timesteps", str(TOTAL), "--log-dir", run_dir])
    monkeypatch.undo()
    assert stop.value.code == 2 and len(calls) == 2
    assert sorted(f for f in os.listdir(run_dir) if f.endswith((".pt", ".tmp"))) == ["checkpoint.pt"]
    R.main(["--resume", run_dir, "--no-progress-bar"])
    assert logs(run_dir) == logs(ref_dir)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_full_disk_is_one_line_on_the_command_line_too(script, tmp_path):
    """The same through the CLI, with the disk made full for model.pt (sitecustomize patches torch.save): stderr is
    one line, exit 2, no traceback."""
    run_dir = str(tmp_path / "run")
    r = run_with_hook(tmp_path, script, "import errno, os, torch\n"
                      "real = torch.save\n"
                      "def save(obj, f, *a, **k):\n"
                      "    if getattr(f, 'name', '').endswith('model.pt.tmp'):\n"
                      "        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))\n"
                      "    return real(obj, f, *a, **k)\n"
                      "torch.save = save\n", *TINY[script], "--total-timesteps", "300", "--log-dir", run_dir)
    lines = r.stderr.strip().splitlines()
    model = os.path.join(run_dir, "model.pt")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert lines[-1] == f"{script}.py: error: cannot write {model} (No space left on device); the one before it, if " \
                        f"any, is whole"
    assert not os.path.exists(model) and not os.path.exists(model + ".tmp")


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_read_only_run_folder_is_one_line_before_anything_is_written(script, tmp_path, monkeypatch):
    """A new run and a --resume into a folder this user cannot write: one line, exit 2, the folder as it was. Root
    writes anywhere, so the check (os.access) is made to say no; a non-root user also meets the real thing."""
    R = load(script)
    done = str(tmp_path / "done")
    R.main(TINY[script] + ["--total-timesteps", "500", "--log-dir", done])
    unfinished(done)
    fresh = str(tmp_path / "fresh")
    os.mkdir(fresh)
    real_access = os.access
    for flags, run_dir in [(TINY[script] + ["--log-dir", fresh], fresh), (["--resume", done], done)]:
        before = folder_digest(run_dir)
        monkeypatch.setattr(R.os, "access", lambda path, mode: path != run_dir and real_access(path, mode))
        with pytest.raises(SystemExit) as stop:
            R.main(flags)
        monkeypatch.undo()
        assert stop.value.code == 2 and folder_digest(run_dir) == before
    if os.geteuid() != 0:
        os.chmod(fresh, 0o555)
        r = run_cli(script, *TINY[script], "--log-dir", fresh)
        assert r.returncode == 2 and r.stderr.strip().splitlines() == [
            f"{script}.py: error: cannot use {fresh} as a run folder (it is read-only)"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_read_only_message_is_one_line_on_the_command_line(script, tmp_path):
    run_dir = str(tmp_path / "ro")
    os.mkdir(run_dir)
    r = run_with_hook(tmp_path, script, f"import os\nreal = os.access\n"
                      f"os.access = lambda p, m, **k: p != {run_dir!r} and real(p, m, **k)\n",
                      *TINY[script], "--log-dir", run_dir)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"{script}.py: error: cannot use {run_dir} as a run folder (it is read-only)"], r.stderr
    assert os.listdir(run_dir) == []


def second_save_fails(calls, failure):
    """A torch.save that writes the first checkpoint whole and, at the second, part of one, then raises `failure`."""
    real_save = torch.save

    def save(obj, f, *args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            return real_save(obj, f, *args, **kwargs)
        f.write(b"\x80\x02part of a checkpoint")
        raise failure
    return save


def test_an_interrupted_checkpoint_write_leaves_the_previous_one_usable(reference, tmp_path, monkeypatch):
    script, _ = reference
    R = load(script)
    run_dir = str(tmp_path / "atomic")
    calls = []  # the process is stopped while writing its second checkpoint
    monkeypatch.setattr(R.torch, "save", second_save_fails(calls, KeyboardInterrupt()))
    with pytest.raises(SystemExit):
        R.main(TINY[script] + ["--total-timesteps", "1000", "--log-dir", run_dir])
    monkeypatch.undo()
    assert len(calls) == 2
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    # the first checkpoint, at the first episode end at or after step 400 (Pendulum's 200-step episodes: 400 itself)
    ends = [int(r["global_step"]) for r in read_csv(os.path.join(run_dir, "progress.csv"))]
    assert state["script"] == script and state["loop"]["global_step"] == min(s for s in ends if s >= 400)
    R.main(["--resume", run_dir, "--no-progress-bar"])
    assert int(read_csv(os.path.join(run_dir, "evals.csv"))[-1]["global_step"]) == 1000


@pytest.mark.parametrize("damage, message", [
    ("truncate", "truncated or corrupt"),
    ("other_script", "was not written by"),
    ("other_n", "members"),
    ("missing", "checkpoint.pt (missing)"),
    ("older_loop", "was written by another version of"),
])
def test_bad_checkpoints_exit_with_one_line_and_leave_the_folder_as_it_was(reference, tmp_path, damage, message):
    script, _ = reference
    run_dir = str(tmp_path / damage)
    load(script).main(TINY[script] + ["--total-timesteps", "700", "--log-dir", run_dir])
    path = os.path.join(run_dir, "checkpoint.pt")
    if damage == "truncate":
        data = open(path, "rb").read()
        open(path, "wb").write(data[: len(data) // 2])
    elif damage == "other_script":
        state = torch.load(path, weights_only=False)
        state["script"] = "rde_other"
        torch.save(state, path)
    elif damage == "other_n":
        state = torch.load(path, weights_only=False)
        state["num_members"] += 1
        torch.save(state, path)
    elif damage == "older_loop":  # a checkpoint of a version whose loop carried other fields
        state = torch.load(path, weights_only=False)
        del state["loop"]["ep_return"]
        torch.save(state, path)
    else:
        os.remove(path)
    before = folder_digest(run_dir)
    r = run_cli(script, "--resume", run_dir, "--no-progress-bar")
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert folder_digest(run_dir) == before


def test_resume_of_a_folder_that_is_not_a_run(tmp_path):
    for script in SCRIPTS:
        r = run_cli(script, "--resume", str(tmp_path / "nothing"))
        assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "config.json" in r.stderr


def start(script, *flags):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, f"{script}.py"), *map(str, flags)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(path, proc, seconds=240):
    deadline = time.time() + seconds
    while not os.path.exists(path) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the first run ended before the second started"


@pytest.mark.parametrize("script", SCRIPTS)
def test_one_writer_per_run_folder_and_a_dead_runs_lock_is_free(script, tmp_path):
    """Two runs into one --log-dir: while the first runs, a second is refused in one line (a new run, and a --resume
    of the first) and writes nothing; once the first is killed (-9: no clean-up of its own), its lock is gone with
    it: a new run is then refused for the logs the folder holds, not for a lock."""
    run_dir = str(tmp_path / "race")
    first = start(script, *TINY[script], "--total-timesteps", 100_000, "--log-dir", run_dir)
    wait_for(os.path.join(run_dir, "checkpoint.pt"), first)
    for flags in (TINY[script] + ["--seed", "2", "--log-dir", run_dir], ["--resume", run_dir]):
        r = run_cli(script, *flags)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and f"{run_dir} is in use by another run" in lines[0], r.stderr
    assert first.poll() is None, "the first run ended before the second was refused"
    first.send_signal(signal.SIGKILL)
    assert first.wait() == -signal.SIGKILL
    assert json.load(open(os.path.join(run_dir, "config.json")))["seed"] == 1  # the refused run wrote nothing
    r = run_cli(script, *TINY[script], "--total-timesteps", 300, "--seed", 2, "--log-dir", run_dir)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and f"{run_dir} holds another run's logs" in lines[0], r.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_refuses_a_log_shorter_than_its_checkpoint_counts_and_leaves_the_folder_as_it_was(script, tmp_path):
    run_dir = str(tmp_path / "cut")
    load(script).main(TINY[script] + ["--total-timesteps", "900", "--log-dir", run_dir])
    for name, cut in [("progress.csv", lambda lines: []), ("evals.csv", lambda lines: lines[:2]),
                      ("resets.csv", lambda lines: lines[:-1] + [lines[-1][:-3]])]:  # emptied, rows lost, half a row
        path = os.path.join(run_dir, name)
        whole = open(path, "rb").read()
        open(path, "wb").writelines(cut(whole.splitlines(keepends=True)))
        before = folder_digest(run_dir)
        r = run_cli(script, "--resume", run_dir, "--no-progress-bar")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and f"{path} is shorter than its checkpoint counts" in lines[0], r.stderr
        assert folder_digest(run_dir) == before
        open(path, "wb").write(whole)
    unfinished(run_dir)
    r = run_cli(script, "--resume", run_dir, "--no-progress-bar")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_refuses_a_config_json_of_wrong_values_or_missing_a_runs_key_in_one_line(script, tmp_path):
    run_dir = str(tmp_path / "run")
    load(script).main(TINY[script] + ["--total-timesteps", "500", "--log-dir", run_dir])
    path = os.path.join(run_dir, "config.json")
    config = json.load(open(path))
    for damaged, message in [({**config, "seed": "one"}, "seed 1 (config.json: 'one')"),
                             ({**config, "batch_size": [32]}, "batch_size 32 (config.json: [32])"),
                             ({**config, "env": [config["env"]]}, f"env '{config['env']}' (config.json: ['"),
                             ({**config, "progress_bar": "no", "threads": "2"}, "threads 0 (config.json: '2')"),
                             ({k: v for k, v in config.items() if k != "seed"}, "seed 1 (config.json: 'unknown')"),
                             ({**config, "script": "rde_other"}, f"holds no {script}.py command line"),
                             ([config], f"holds no {script}.py command line")]:
        json.dump(damaged, open(path, "w"))
        before = folder_digest(run_dir)
        r = run_cli(script, "--resume", run_dir)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
        assert folder_digest(run_dir) == before
