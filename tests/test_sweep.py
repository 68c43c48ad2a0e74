"""sweep.py: the command matrix of each suite, resume by run folder, parallel local runs, failures
reported, and the Slurm array script (valid bash; array index -> command)."""
import json
import os
import shlex
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, load, read_csv

SW = load("sweep")


@pytest.fixture(autouse=True)
def in_repo(monkeypatch):
    monkeypatch.chdir(ROOT)  # the scripts' paths in the commands are relative to the repository root


def commands(*argv):
    args = SW.parse_args(list(argv))
    return SW.matrix(args)


def write_run(folder, total, eval_steps, **config):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "config.json"), "w") as f:
        json.dump({"total_timesteps": total, "num_members": 1, "reset_interval": 0, **config}, f)
    with open(os.path.join(folder, "evals.csv"), "w") as f:
        f.write("global_step,return_mean,return_std\n" + "".join(f"{s},1.0,0.0\n" for s in eval_steps))


# ----------------------------------------------------------------------------- the command matrix
@pytest.mark.parametrize("suite, script, tasks, rrs", [
    ("dmc", "rde_sac.py", 9, ["1", "2", "4"]),
    ("atari", "rde_dqn.py", 26, ["1", "2", "4"]),
    ("minigrid", "rde_dqn.py", 5, ["0.5", "1", "2"]),
    ("safe", "rde_wcsac.py", 3, ["1"]),
])
def test_each_suite_has_tasks_x_replay_ratios_x_three_methods_x_five_seeds(suite, script, tasks, rrs):
    runs = commands("--suite", suite)
    assert len(runs) == tasks * len(rrs) * 3 * 5
    assert len({folder for folder, _ in runs}) == len(runs)  # one folder per run
    assert {argv[1] for _, argv in runs} == {script}
    assert len({argv[argv.index("--env") + 1] for _, argv in runs}) == tasks
    assert sorted({argv[argv.index("--replay-ratio") + 1] for _, argv in runs}, key=float) == rrs
    assert sorted({argv[argv.index("--seed") + 1] for _, argv in runs}) == ["1", "2", "3", "4", "5"]


def test_exact_commands_and_folders():
    runs = commands("--suite", "dmc")
    assert shlex.join(runs[0][1]) == ("python rde_sac.py --env acrobot-swingup --seed 1 --replay-ratio 1 "
                                      "--num-members 1 --reset-interval 0 "
                                      "--log-dir runs/dmc/acrobot-swingup/SAC_rr1/seed1 --no-progress-bar")
    assert runs[5] == ("runs/dmc/acrobot-swingup/SR+SAC_rr1/seed1",
                       ["python", "rde_sac.py", "--env", "acrobot-swingup", "--seed", "1", "--replay-ratio", "1",
                        "--num-members", "1", "--log-dir", "runs/dmc/acrobot-swingup/SR+SAC_rr1/seed1",
                        "--no-progress-bar"])
    runs = commands("--suite", "minigrid", "--envs", "MiniGrid-FourRooms-v0", "--methods", "RDE+X", "--seeds", "3",
                    "--root", "out", "--replay-ratios", "0.5", "--", "--total-timesteps", "1000")
    assert runs == [("out/minigrid/MiniGrid-FourRooms-v0/RDE+DQN_rr0.5/seed3",
                     ["python", "rde_dqn.py", "--env", "MiniGrid-FourRooms-v0", "--seed", "3", "--replay-ratio", "0.5",
                      "--num-members", "2", "--log-dir", "out/minigrid/MiniGrid-FourRooms-v0/RDE+DQN_rr0.5/seed3",
                      "--no-progress-bar", "--total-timesteps", "1000"])]
    atari = commands("--suite", "atari", "--envs", "Pong", "--seeds", "1", "--replay-ratios", "4")
    assert [folder for folder, _ in atari] == ["runs/atari/Pong/DQN_rr4/seed1", "runs/atari/Pong/SR+DQN_rr4/seed1",
                                               "runs/atari/Pong/RDE+DQN_rr4/seed1"]
    safe = commands("--suite", "safe", "--seeds", "1", "--methods", "SR+WCSAC")
    # Fig. 6's three Safety Gym tasks, run by the safety stack's interpreter (setup_safety.sh)
    assert [argv[argv.index("--env") + 1] for _, argv in safe] == ["SafetyPointGoal1-v0", "SafetyPointButton1-v0",
                                                                    "SafetyCarGoal1-v0"]
    assert shlex.join(safe[0][1]) == (".venv-safety/bin/python rde_wcsac.py --env SafetyPointGoal1-v0 --seed 1 "
                                      "--replay-ratio 1 --num-members 1 "
                                      "--log-dir runs/safe/SafetyPointGoal1-v0/SR+WCSAC_rr1/seed1 "
                                      "--no-progress-bar")
    assert commands("--suite", "safe", "--python", "py310")[0][1][0] == "py310"


def test_reset_interval_goes_to_sr_and_rde_only_and_cannot_be_passed_through():
    runs = commands("--suite", "dmc", "--envs", "Pendulum-v1", "--seeds", "1", "--replay-ratios", "2",
                    "--reset-interval", "6000")
    flags = [argv[argv.index("--num-members"):argv.index("--log-dir")] for _, argv in runs]
    assert flags == [["--num-members", "1", "--reset-interval", "0"],
                     ["--num-members", "1", "--reset-interval", "6000"],
                     ["--num-members", "2", "--reset-interval", "6000"]]
    for extra in (["--reset-interval", "5"], ["--num-members=3"]):
        r = subprocess.run([sys.executable, "sweep.py", "--suite", "dmc", "--", *extra], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and "would change the methods themselves" in r.stderr


def test_methods_by_any_name_and_rde_members():
    assert SW.parse_methods(["sac", "SR+SAC,rde"], "SAC") == ["X", "SR+X", "RDE+X"]
    runs = commands("--suite", "dmc", "--envs", "cheetah-run", "--methods", "rde", "--seeds", "1", "--replay-ratios",
                    "1", "--rde-members", "4")
    assert runs[0][1][runs[0][1].index("--num-members") + 1] == "4"


@pytest.mark.parametrize("argv, message", [
    (["--suite", "mujoco"], "invalid choice: 'mujoco'"),
    (["--suite", "dmc", "--methods", "PPO"], "unknown method 'PPO'"),
    (["--suite", "dmc", "--replay-ratios", "0"], "--replay-ratios must be > 0"),
    (["--envs", "x"], "--suite is required"),
])
def test_bad_input_exits_with_one_line(argv, message):
    r = subprocess.run([sys.executable, "sweep.py", *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.stderr


def test_the_safe_suite_without_the_safety_stack_is_refused_with_one_line(monkeypatch, capsys):
    monkeypatch.setitem(SW.SUITES, "safe", {**SW.SUITES["safe"], "python": ".venv-nowhere/bin/python"})
    with pytest.raises(SystemExit) as exit_info:
        SW.parse_args(["--suite", "safe", "--run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and "bash setup_safety.sh" in err[0]


# ----------------------------------------------------------------------------- run state and resume
def test_run_state_follows_the_final_evaluation_rule(tmp_path):
    assert SW.run_state(str(tmp_path / "none")) == "absent"
    write_run(tmp_path / "done", 300, [100, 200, 300])
    assert SW.run_state(str(tmp_path / "done")) == "complete"
    write_run(tmp_path / "cut", 300, [100, 200])
    assert SW.run_state(str(tmp_path / "cut")) == "interrupted"
    (tmp_path / "started").mkdir()  # killed before it wrote config.json
    assert SW.run_state(str(tmp_path / "started")) == "interrupted"
    assert SW.move_aside(str(tmp_path / "cut")) == str(tmp_path / "cut.interrupted-1")
    write_run(tmp_path / "cut", 300, [])
    assert SW.move_aside(str(tmp_path / "cut")) == str(tmp_path / "cut.interrupted-2")


TINY = ["--hidden-size", "16", "--batch-size", "32", "--learning-starts", "100", "--eval-episodes", "1",
        "--total-timesteps", "200", "--eval-interval", "200"]


def test_resume_skips_the_complete_run_and_reruns_the_interrupted_one_after_moving_it_aside(tmp_path, capsys):
    root = tmp_path / "runs"
    done, cut = root / "dmc/Pendulum-v1/SAC_rr1/seed1", root / "dmc/Pendulum-v1/SAC_rr1/seed2"
    write_run(done, 200, [100, 200])
    write_run(cut, 300, [150])
    before = (done / "evals.csv").read_text()
    SW.main(["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds", "1", "2",
             "--root", str(root), "--run", "--", *TINY])
    out = capsys.readouterr().out
    assert f"skip (complete): {done}" in out
    assert f"interrupted, moved aside to {cut}.interrupted-1; rerunning: {cut}" in out
    assert (done / "evals.csv").read_text() == before and not (done / "sweep.log").exists()  # untouched
    assert [e["global_step"] for e in read_csv(f"{cut}.interrupted-1/evals.csv")] == ["150"]  # kept, not deleted
    assert SW.run_state(str(cut)) == "complete" and (cut / "sweep.log").exists()
    assert json.load(open(cut / "config.json"))["total_timesteps"] == 200


def test_a_finished_run_of_other_settings_is_moved_aside_and_run_again_never_skipped(tmp_path, capsys):
    root = tmp_path / "runs"
    argv = ["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds", "1",
            "--root", str(root), "--run", "--", *TINY]
    SW.main(argv)
    folder = root / "dmc/Pendulum-v1/SAC_rr1/seed1"
    assert SW.run_state(str(folder)) == "complete"
    capsys.readouterr()
    SW.main(argv)  # the same settings: skipped
    assert f"skip (complete): {folder}" in capsys.readouterr().out
    SW.main(argv[:-len(TINY)] + [*TINY[:-4], "--total-timesteps", "300", "--eval-interval", "300", "--hidden-size",
                                 "8"])
    out = capsys.readouterr().out
    assert "skip (complete)" not in out
    assert (f"run of other settings (total_timesteps 200 -> 300, hidden_size 16 -> 8, eval_interval 200 -> 300), "
            f"moved aside to {folder}.interrupted-1; rerunning: {folder}") in out
    assert json.load(open(f"{folder}.interrupted-1/config.json"))["total_timesteps"] == 200  # kept
    config = json.load(open(folder / "config.json"))
    assert (config["total_timesteps"], config["hidden_size"]) == (300, 8) and SW.run_state(str(folder)) == "complete"


def test_a_run_still_going_is_left_alone_by_a_restarted_sweep(tmp_path, capsys):
    """The sweep killed alone leaves its child writing: a sweep started again must neither resume nor move aside
    the folder that child holds (its lock says so), and says so; the sweep fails until that run is over."""
    root = tmp_path / "runs"
    folder = root / "dmc/Pendulum-v1/SAC_rr1/seed1"
    child = subprocess.Popen([sys.executable, os.path.join(ROOT, "rde_sac.py"), "--env", "Pendulum-v1", *TINY[:-4],
                              "--total-timesteps", "100000", "--eval-interval", "100000", "--num-members", "1",
                              "--reset-interval", "0", "--seed", "1", "--log-dir", str(folder), "--no-progress-bar"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while not (folder / "progress.csv").exists() and child.poll() is None:
            time.sleep(0.05)
        assert SW.run_state(str(folder)) == "running"
        with pytest.raises(SystemExit):
            SW.main(["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds",
                     "1", "--root", str(root), "--run", "--", *TINY])
        captured = capsys.readouterr()
        assert f"still running in another process (an earlier sweep's?), left alone: {folder}" in captured.out
        assert "1 runs still running elsewhere were left alone" in captured.err
        assert not os.path.exists(f"{folder}.interrupted-1") and child.poll() is None
    finally:
        child.kill()
        child.wait()
    assert SW.run_state(str(folder)) == "interrupted"  # its lock died with it


def test_an_interrupted_run_with_a_checkpoint_is_resumed_in_place(tmp_path, capsys):
    """A real run killed after its checkpoint (here: its logs cut back to before the final evaluation, as
    a kill leaves them) is continued with --resume, not moved aside, and ends as the uninterrupted run."""
    root = tmp_path / "runs"
    folder = root / "dmc/Pendulum-v1/SAC_rr1/seed1"
    argv = ["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds", "1",
            "--root", str(root), "--run", "--", *TINY[:-4], "--total-timesteps", "500", "--eval-interval", "100",
            "--checkpoint-interval", "200"]
    SW.main(argv)
    complete = read_csv(folder / "evals.csv")
    lines = (folder / "evals.csv").read_text().splitlines(keepends=True)
    (folder / "evals.csv").write_text("".join(lines[:5]))  # as if killed after the checkpoint at step 400
    assert SW.run_state(str(folder)) == "resumable"
    capsys.readouterr()
    SW.main(argv)
    out = capsys.readouterr().out
    assert f"interrupted, resuming from its checkpoint: {folder}" in out and "moved aside" not in out
    assert not os.path.exists(f"{folder}.interrupted-1")
    assert read_csv(folder / "evals.csv") == complete and SW.run_state(str(folder)) == "complete"


def test_a_failed_run_is_reported_with_its_exit_status_and_log_tail_and_fails_the_sweep(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        SW.main(["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds", "1",
                 "--root", str(tmp_path), "--run", "--", "--batch-size", "x"])
    assert e.value.code == 1
    captured = capsys.readouterr()
    assert "FAILED, exit status 2" in captured.out
    assert "rde_sac.py: error: argument --batch-size: need a whole number >= 1, got 'x'" in captured.out  # the log's tail
    assert "1 of 1 runs FAILED" in captured.err


STUB = '''import json, os, sys, time
argv = sys.argv[1:]
folder = argv[argv.index("--log-dir") + 1]
os.makedirs(folder, exist_ok=True)
start = time.time()
time.sleep(float(os.environ.get("STUB_SLEEP", "0")))
total = 100
json.dump({"total_timesteps": total}, open(os.path.join(folder, "config.json"), "w"))
last = total if "--seed" in argv and argv[argv.index("--seed") + 1] != "13" else 50  # seed 13 stops short
open(os.path.join(folder, "evals.csv"), "w").write(f"global_step,return_mean,return_std\\n{last},1,0\\n")
open(os.path.join(folder, "times"), "w").write(f"{start} {time.time()}")
'''


@pytest.fixture
def stub_suite(tmp_path, monkeypatch):
    script = tmp_path / "stub.py"
    script.write_text(STUB)
    monkeypatch.setitem(SW.SUITES, "stub", {"script": str(script), "base": "SAC", "rrs": [1], "envs": ["e"]})
    return tmp_path


def test_workers_run_in_parallel(stub_suite, capsys, monkeypatch):
    monkeypatch.setenv("STUB_SLEEP", "1.5")
    SW.main(["--suite", "stub", "--methods", "X", "--seeds", "1", "2", "--root", str(stub_suite / "r"), "--run",
             "--workers", "2"])
    (a0, a1), (b0, b1) = [map(float, (stub_suite / f"r/stub/e/SAC_rr1/seed{s}/times").read_text().split())
                          for s in (1, 2)]
    assert a0 < b1 and b0 < a1  # the two runs overlapped in time
    assert capsys.readouterr().out.count(": done") == 2


def test_a_run_that_exits_0_without_its_final_evaluation_is_a_failure(stub_suite, capsys):
    with pytest.raises(SystemExit):
        SW.main(["--suite", "stub", "--methods", "X", "--seeds", "1", "13", "--root", str(stub_suite / "r"), "--run"])
    out = capsys.readouterr().out
    assert "seed1 (" in out and "FAILED, exit status 0 but no final evaluation in evals.csv" in out


# ----------------------------------------------------------------------------- the Slurm array script
def slurm(tmp_path, *extra):
    path = tmp_path / "job.sbatch"
    argv = ["--suite", "minigrid", "--envs", "MiniGrid-FourRooms-v0", "CartPole-v1", "--seeds", "1", "2", "--root",
            str(tmp_path / "runs"), "--python", sys.executable, "--slurm", str(path), "--partition", "gpu", "--time",
            "12:00:00", "--cpus", "4", "--gpus", "1", "--mem", "32G", "--max-parallel", "10", *extra]
    SW.main(argv)
    runs = SW.matrix(SW.parse_args(argv), python=sys.executable)
    return path, runs


def run_task(path, i, **env):
    return subprocess.run(["bash", str(path)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "SWEEP_RUNNER": "echo", **({} if i is None else
                                                                       {"SLURM_ARRAY_TASK_ID": str(i)}), **env})


def test_slurm_script_is_valid_bash_with_the_resources_asked_for(tmp_path):
    path, runs = slurm(tmp_path, "--", "--total-timesteps", "5000")
    assert len(runs) == 2 * 3 * 3 * 2
    assert subprocess.run(["bash", "-n", str(path)], capture_output=True).returncode == 0
    text = path.read_text()
    for line in ["#SBATCH --array=0-35%10", "#SBATCH --partition=gpu", "#SBATCH --time=12:00:00",
                 "#SBATCH --cpus-per-task=4", "#SBATCH --gpus=1", "#SBATCH --mem=32G",
                 "export MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=268435456"]:
        assert line in text.splitlines()
    assert text.startswith("#!/bin/bash\n")
    assert f"#SBATCH --output={tmp_path}/runs/slurm/rde-minigrid_%A_%a.out" in text.splitlines()
    assert (tmp_path / "runs" / "slurm").is_dir()  # Slurm does not create the folder of --output
    assert all("#SBATCH" not in line for line in text.split("set -euo pipefail")[1].splitlines())  # directives first


def test_slurm_array_index_selects_its_command(tmp_path):
    path, runs = slurm(tmp_path, "--", "--total-timesteps", "5000")
    for i in [0, 1, 17, 35]:
        r = run_task(path, i)
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines()[-1] == shlex.join(runs[i][1])  # what the runner was given
        assert shlex.split(r.stdout.splitlines()[-1])[-2:] == ["--total-timesteps", "5000"]


def test_slurm_task_skips_a_complete_folder_and_moves_an_interrupted_one_aside(tmp_path):
    path, runs = slurm(tmp_path)
    write_run(runs[3][0], 300, [300])
    r = run_task(path, 3)
    assert r.returncode == 0 and r.stderr.strip() == f"skip (complete): {runs[3][0]}" and not r.stdout
    write_run(runs[4][0], 300, [100])
    r = run_task(path, 4)
    assert f"interrupted, moved aside to {runs[4][0]}.interrupted-1" in r.stderr
    assert os.path.isdir(f"{runs[4][0]}.interrupted-1") and r.stdout.splitlines()[-1] == shlex.join(runs[4][1])


def test_slurm_task_resumes_a_folder_with_a_checkpoint(tmp_path):
    path, runs = slurm(tmp_path)
    write_run(runs[5][0], 300, [100], num_members=2)  # RDE+DQN's
    open(os.path.join(runs[5][0], "checkpoint.pt"), "wb").close()
    r = run_task(path, 5)
    assert r.returncode == 0 and not os.path.exists(f"{runs[5][0]}.interrupted-1")
    assert shlex.split(r.stdout.splitlines()[-1]) == [*runs[5][1][:2], "--resume", runs[5][0], "--no-progress-bar"]


def test_slurm_script_without_an_array_index_stops_with_a_message(tmp_path):
    path, _ = slurm(tmp_path)
    r = run_task(path, None)
    assert r.returncode != 0 and "submit with sbatch" in r.stderr


def test_runs_get_one_thread_per_worker_and_glibcs_thresholds_unless_the_user_set_them(tmp_path, monkeypatch):
    """The scripts no longer call mallopt: sweep.py hands its runs glibc's thresholds through the environment
    (docs/speed.md), and OMP_NUM_THREADS as cores over workers, each only where the user's environment has none."""
    seen = []

    class Child:
        def wait(self):
            return 1

    def fake_popen(argv, env=None, **kwargs):
        seen.append(env)
        return Child()
    monkeypatch.setattr(SW.subprocess, "Popen", fake_popen)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1")
    assert SW.run_local([(str(tmp_path / "run"), ["python", "rde_sac.py"])], 1) == 1
    assert seen[0]["MALLOC_MMAP_THRESHOLD_"] == "33554432" and seen[0]["MALLOC_TRIM_THRESHOLD_"] == "1"
    assert seen[0]["OMP_NUM_THREADS"] == str(max(1, os.cpu_count() or 1))


def test_slurm_task_reruns_a_complete_run_of_other_settings_as_run_does(tmp_path):
    """As --run (changed_settings): a finished run whose config.json differs from the task's command is moved aside
    and run again, never skipped as complete."""
    path, runs = slurm(tmp_path, "--", "--total-timesteps", "5000")
    write_run(runs[3][0], 300, [300])
    r = run_task(path, 3)
    assert r.returncode == 0 and "skip" not in r.stderr
    assert (f"run of other settings (total_timesteps 300 -> 5000), moved aside to {runs[3][0]}.interrupted-1; "
            f"rerunning: {runs[3][0]}") in r.stderr
    assert r.stdout.splitlines()[-1] == shlex.join(runs[3][1]) and os.path.isdir(f"{runs[3][0]}.interrupted-1")
    write_run(runs[3][0], 5000, [5000])
    assert run_task(path, 3).stderr.strip() == f"skip (complete): {runs[3][0]}"  # the same settings: skipped


def test_slurm_script_asks_for_a_signal_before_the_time_limit_and_may_requeue(tmp_path):
    path, _ = slurm(tmp_path)
    lines = path.read_text().splitlines()
    for line in ["#SBATCH --signal=B:USR1@600", "#SBATCH --requeue", "#SBATCH --open-mode=append"]:
        assert line in lines
    path, _ = slurm(tmp_path, "--signal-before", "1800")
    assert "#SBATCH --signal=B:USR1@1800" in path.read_text().splitlines()
    r = subprocess.run([sys.executable, "sweep.py", "--suite", "dmc", "--slurm", str(tmp_path / "x"),
                        "--signal-before", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--signal-before must be 1 to 65535" in r.stderr


def test_the_printed_summary_counts_every_state(tmp_path, capsys):
    root = tmp_path / "runs"
    argv = ["--suite", "dmc", "--envs", "Pendulum-v1", "--methods", "X", "--replay-ratios", "1", "--seeds", "1", "2",
            "3", "4", "--root", str(root)]
    folders = [folder for folder, _ in commands(*argv)]
    write_run(folders[0], 300, [300])
    write_run(folders[1], 300, [100])
    open(os.path.join(folders[1], "checkpoint.pt"), "wb").close()
    write_run(folders[2], 300, [100])
    SW.main(argv)
    assert capsys.readouterr().err.strip() == ("4 runs: 1 complete, 1 resumable, 1 interrupted, 0 running, "
                                               "1 not started")


# ----------------------------------------------------------------------------- signals
# A run that stops as the scripts will: on SIGTERM or SIGINT it records the signal, takes a while (the rest of its
# episode, STUB_STOP seconds), writes its checkpoint (unless STUB_CHECKPOINT=0) and exits 3.
SIGNAL_STUB = '''import os, signal, sys, time
argv = sys.argv[1:]
folder = argv[argv.index("--log-dir") + 1]
os.makedirs(folder, exist_ok=True)
def stop(signum, frame):
    open(os.path.join(folder, "signal"), "a").write(signal.Signals(signum).name + "\\n")
    time.sleep(float(os.environ.get("STUB_STOP", "1")))
    if os.environ.get("STUB_CHECKPOINT") != "0":
        open(os.path.join(folder, "checkpoint.pt"), "w").close()
    sys.exit(3)
signal.signal(signal.SIGTERM, stop)
signal.signal(signal.SIGINT, stop)
open(os.path.join(folder, "started"), "w").write(str(os.getpid()))
time.sleep(120)
'''
STUB_SUITE = {"base": "SAC", "rrs": [1], "envs": ["e"]}


@pytest.fixture
def signal_stub(tmp_path):
    """The stub's script; at the end of the test every process it started, and the stub runs, are gone."""
    script = tmp_path / "signal_stub.py"
    script.write_text(SIGNAL_STUB)
    yield script
    for pid_file in tmp_path.glob("**/started"):
        if not gone(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


def started(folder, process, timeout=30):
    """The run's pid, once it has set its signal handlers (the sweep or task `process` still going)."""
    end = time.time() + timeout
    while not os.path.exists(os.path.join(folder, "started")) and process.poll() is None and time.time() < end:
        time.sleep(0.05)
    assert process.poll() is None, process.communicate()
    time.sleep(0.2)  # the pid written in full
    return int(open(os.path.join(folder, "started")).read())


def finish(process, timeout=30):
    """(stdout, stderr) of `process`, killed if it has not exited within `timeout` seconds."""
    try:
        return process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()


def sweep_process(script, root, *argv, **env):
    """sweep.py --run on the stub suite of `script`, as its own process, to be sent signals."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import sweep; "
            "sweep.SUITES['stub'] = {'script': sys.argv[2], **%r}; sweep.main(sys.argv[3:])" % STUB_SUITE)
    return subprocess.Popen([sys.executable, "-c", code, ROOT, str(script), "--suite", "stub", "--methods", "X",
                             "--root", str(root), "--run", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, **env})


def gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_sweep_goes_on_to_its_run_which_it_waits_for(signal_stub, tmp_path, signum):
    """Killed alone, the sweep would leave its run training as an orphan, and a sweep started again would train a
    second run beside it: the signal goes on to the run, the sweep waits for its checkpoint, starts no other run,
    and says so in one line; then it ends by that signal, so that a shell script running it stops too."""
    root = tmp_path / "r"
    first, second = root / "stub/e/SAC_rr1/seed1", root / "stub/e/SAC_rr1/seed2"
    sweep = sweep_process(signal_stub, root, "--seeds", "1", "2", "--workers", "1")
    pid = started(first, sweep)
    sweep.send_signal(signum)
    out, err = finish(sweep)
    name = signal.Signals(signum).name
    assert sweep.returncode == -signum, (out, err)
    assert (first / "signal").read_text() == f"{name}\n"  # passed on, once
    assert (first / "checkpoint.pt").exists() and gone(pid)  # waited for
    assert not second.exists()  # not started after the signal
    assert err.splitlines() == [f"sweep.py: stopped by {name}: 1 of 2 runs started, 0 complete, 1 resumable, "
                                "0 interrupted; sweep.py --run again goes on from there"]
    assert f"{first} (" in out and f"stopped by {name}, exit status 3, resumable" in out
    assert SW.run_state(str(first)) == "resumable"


def test_a_second_signal_kills_the_runs(signal_stub, tmp_path):
    root = tmp_path / "r"
    folder = root / "stub/e/SAC_rr1/seed1"
    sweep = sweep_process(signal_stub, root, "--seeds", "1", STUB_STOP="100")
    pid = started(folder, sweep)
    sweep.send_signal(signal.SIGTERM)
    while not (folder / "signal").exists() and sweep.poll() is None:
        time.sleep(0.05)
    sweep.send_signal(signal.SIGTERM)
    out, err = finish(sweep, timeout=20)
    assert gone(pid) and sweep.returncode == -signal.SIGTERM
    assert "sweep.py: SIGTERM: runs killed" in out and len(err.splitlines()) == 1
    assert (folder / "signal").read_text() == "SIGTERM\n" and not (folder / "checkpoint.pt").exists()


@pytest.mark.parametrize("signame, checkpoint, requeued", [("USR1", "1", True), ("TERM", "1", False),
                                                            ("USR1", "0", False)])
def test_slurm_task_passes_its_signal_on_waits_and_requeues_after_a_new_checkpoint(signal_stub, tmp_path, monkeypatch,
                                                                                   signame, checkpoint, requeued):
    """Slurm's USR1 (--signal-before seconds before the time limit) or a scancel's TERM reaches the batch shell alone:
    it goes on to the run as SIGTERM, the task waits for the run to stop, and after USR1 it is requeued where the run
    wrote a new checkpoint to go on from (else it would start over at every requeue)."""
    monkeypatch.setitem(SW.SUITES, "stub", {"script": str(signal_stub), **STUB_SUITE})
    path, root = tmp_path / "job.sbatch", tmp_path / "r"
    SW.main(["--suite", "stub", "--methods", "X", "--seeds", "1", "--root", str(root), "--python", sys.executable,
             "--slurm", str(path)])
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f"#!/bin/sh\necho \"$@\" >> {tmp_path}/scontrol\n")
    (bin_dir / "scontrol").chmod(0o755)
    task = subprocess.Popen(["bash", str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_ARRAY_TASK_ID": "0",
                                 "SLURM_ARRAY_JOB_ID": "77", "STUB_CHECKPOINT": checkpoint})
    folder = root / "stub/e/SAC_rr1/seed1"
    pid = started(folder, task)
    task.send_signal(getattr(signal, f"SIG{signame}"))
    out, err = finish(task)
    assert (folder / "signal").read_text() == "SIGTERM\n" and gone(pid)
    assert task.returncode == 3, (out, err)  # the run's own exit status
    assert os.path.exists(tmp_path / "scontrol") == requeued
    if requeued:
        assert (tmp_path / "scontrol").read_text() == "requeue 77_0\n" and "requeued" in out
    elif signame == "USR1":
        assert "not requeued: the run wrote no checkpoint in this task" in out


def test_a_shell_script_running_the_sweep_stops_with_it(signal_stub, tmp_path):
    """A Ctrl-C reaches the shell and the sweep: the shell goes on after a program that exited of itself, so the sweep
    must end by the signal, not exit 130, or a script of several sweeps (benchmarks/*.sh) would start the next."""
    script = tmp_path / "two.sh"
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import sweep; "
            "sweep.SUITES['stub'] = {'script': sys.argv[2], **%r}; sweep.main(sys.argv[3:])" % STUB_SUITE)
    sweep = shlex.join([sys.executable, "-c", code, ROOT, str(signal_stub), "--suite", "stub", "--methods", "X",
                        "--run", "--seeds", "1", "--root"])
    script.write_text(f"{sweep} {tmp_path}/one\n{sweep} {tmp_path}/two\n")
    shell = subprocess.Popen(["bash", "-c", f"bash {script}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True,  # its own process group, for the Ctrl-C
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as from a terminal,
    # also where this test runs as a background job (whose shell has SIGINT ignored, which its children inherit)
    started(tmp_path / "one/stub/e/SAC_rr1/seed1", shell)
    os.killpg(shell.pid, signal.SIGINT)
    finish(shell)
    assert (tmp_path / "one/stub/e/SAC_rr1/seed1/signal").read_text() == "SIGINT\n"
    assert not (tmp_path / "two").exists()
