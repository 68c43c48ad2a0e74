"""The shell tools a user runs before the scripts: setup_safety.sh (the safety stack) and the prepared GPU check."""
import os
import subprocess
import sys

from conftest import ROOT, load


def test_setup_safety_without_python_3_10_says_so_in_one_line(tmp_path):
    env = {**os.environ, "PYTHON310": str(tmp_path / "no-python3.10"), "VENV": str(tmp_path / "venv")}
    r = subprocess.run(["bash", os.path.join(ROOT, "setup_safety.sh")], capture_output=True, text=True, env=env,
                       timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "needs Python 3.10" in lines[0], r.stderr
    assert not os.path.exists(tmp_path / "venv")


def test_the_gpu_check_runs_its_commands_here_on_the_cpu(tmp_path):
    """The same commands as on a GPU (N = 1 and 2, a kill and --resume), tiny, on the CPU: it must be ready to run
    the first time a GPU is lent."""
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "gpu_check.py"), "--device", "cpu",
                        "--quick", "--tasks", "Pendulum-v1", "CartPole-v1", "PendulumSpeedLimit"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=900,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [line.split() for line in r.stdout.splitlines() if line.startswith("rde_")]
    assert [row[0] for row in rows] == ["rde_sac", "rde_dqn", "rde_wcsac"]  # (the Atari row: same code, slower)
    for row in rows:
        assert row[2:4] == ["MLP", "32"] and float(row[-5]) > 0 and float(row[-4]) > 0, row  # N=1 and N=2 steps/s
        assert row[-2:] == ["identical", "logs"], row  # the killed-and-resumed run wrote the uninterrupted logs


def test_the_benchmarks_floor_counts_one_env_steps_matrix_products():
    """benchmarks/common.py flops_per_step, from which the throughput benchmarks' floor comes: the difference of
    two runs of main() is exactly one SAC update and one action choice per env step (set-up, random steps and
    the final evaluation cancel), and a second member doubles it but for the oldest member's critic scoring the N
    proposals (the composite action's, asked at every step once N > 1), so that N = 2's count less N = 1's (what
    print_cost_table takes for one member) is one member's count and that judge's few products."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import numpy as np
    import torch
    from common import flops_per_step
    from torch.utils.flop_counter import FlopCounterMode
    R = load("rde_sac")
    flags = ["--env", "Pendulum-v1", "--hidden-size", "16", "--batch-size", "32", "--reset-interval", "0",
             "--eval-interval", "100000"]
    one = flops_per_step(R, flags + ["--num-members", "1"], learning_starts=40, steps=5)
    ens = R.Ensemble(1, 3, 1, 16, -2 * np.ones(1), 2 * np.ones(1), 1.0)
    rb = R.ReplayBuffer(100, 3, 1, "cpu")
    rb.data.normal_()
    rb.size = 100
    with FlopCounterMode(display=False) as counter:
        R.sac_update(ens, R.make_optimizers(ens, 3e-4), rb.sample(32), 0.99, 0.005, -1.0)
        R.composite_action(ens, torch.zeros(3), 1.0, 0)
    assert one == counter.get_total_flops() > 0
    ens2 = R.Ensemble(2, 3, 1, 16, -2 * np.ones(1), 2 * np.ones(1), 1.0)
    with FlopCounterMode(display=False) as judge:
        ens2.q(torch.zeros(3), torch.zeros(2, 1), member=0)  # the oldest member's twins on the 2 proposals
    assert 0 < judge.get_total_flops() < one / 100
    two = flops_per_step(R, flags + ["--num-members", "2"], learning_starts=40, steps=5)
    assert two == 2 * one + judge.get_total_flops()


def test_the_benchmarks_before_runs_another_checkouts_script_beside_this_one(tmp_path, capsys):
    """--before DIR: benchmarks/common.py script_from loads DIR's script as a module of its own (not this
    checkout's), and script_sps runs that file in a fresh process (which writes its pid and its run); a run that
    fails (common.run_python's, which contention.py runs its children with, in the environment given) and a folder
    without the script are one-line exits; print_against gives each round's ratio and the medians."""
    import pytest
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from common import print_against, run_python, script_from, script_sps
    marker = tmp_path / "pid"
    (tmp_path / "rde_dqn.py").write_text(open(os.path.join(ROOT, "rde_dqn.py")).read()
                                         + f"open({str(marker)!r}, 'w').write(str(os.getpid()))\n")
    before = script_from(str(tmp_path), "rde_dqn")
    assert before.__file__ == str(tmp_path / "rde_dqn.py") and before is not load("rde_dqn")
    marker.unlink()
    flags = ["--env", "CartPole-v1", "--hidden-size", "8", "--batch-size", "8", "--learning-starts", "20",
             "--total-timesteps", "120", "--eval-interval", "1000"]
    sps = script_sps(before, flags, 20)
    assert sps > 0 and int(marker.read_text()) != os.getpid()
    with pytest.raises(SystemExit, match="exited 2: .*--batch-size"):
        script_sps(before, flags + ["--batch-size", "0"], 20)
    assert int(run_python("-c", "import os; print(os.getpid())")) != os.getpid()  # what the child printed
    assert run_python("-c", "import os; print(os.environ['RDE_X'])", env={**os.environ, "RDE_X": "7"}) == "7\n"
    print_against({"a": [2.0, 3.0, 4.0], "b": [1.0, 1.0, 2.0]}, "a", "b")
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert rows == [["round", "b", "SPS", "a", "SPS", "a/b"], ["1", "1.0", "2.0", "2.00"], ["2", "1.0", "3.0", "3.00"],
                    ["3", "2.0", "4.0", "2.00"], ["median", "1.0", "3.0", "2.00"]]
    with pytest.raises(SystemExit, match=f"--before: no rde_sac.py in {tmp_path}"):
        script_from(str(tmp_path), "rde_sac")


def test_contention_starts_two_runs_together_and_times_each(monkeypatch):
    """benchmarks/contention.py wall_seconds: `runs` runs of rde_sac.py started at the same moment, seeds 1, 2, ...,
    each in its own folder and in the environment given (OMP_NUM_THREADS only where the setting gives it), each
    timed from the common start to its own end."""
    import threading
    import time
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import contention
    calls, started = [], threading.Barrier(2, timeout=10)  # both must be running at once, or this times out

    def fake_run(*argv, env):
        calls.append((argv, env))
        started.wait()
        time.sleep(0.2 if "1" == argv[argv.index("--seed") + 1] else 0.4)
    monkeypatch.setattr(contention, "run_python", fake_run)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    seconds = contention.wall_seconds(["--threads", "2"], {}, 2)
    assert 0.2 <= seconds[0] < seconds[1] < 2 and len(calls) == 2
    seeds = sorted(argv[argv.index("--seed") + 1] for argv, _ in calls)
    folders = {argv[argv.index("--log-dir") + 1] for argv, _ in calls}
    assert seeds == ["1", "2"] and len(folders) == 2 and all(argv[-6:-4] == ("--threads", "2") for argv, _ in calls)
    assert all("OMP_NUM_THREADS" not in env for _, env in calls)
    started = threading.Barrier(1)  # one run alone
    contention.wall_seconds([], {"OMP_NUM_THREADS": "1"}, 1)
    assert calls[-1][1]["OMP_NUM_THREADS"] == "1" and calls[-1][0][0].endswith("rde_sac.py")


def test_the_benchmarks_cost_rows_give_n2_over_n1_its_floor_and_the_second_members_time(capsys):
    """benchmarks/common.py print_cost_rows on hand numbers: N = 1 at 100 and 50 steps/s, N = 2 at 50 and 40: N2/N1
    2.00 and 1.25, floor 1 + (1e9 FLOP / 1e11 FLOP/s) * N = 1's steps/s, member ms 1000/50 - 1000/100 = 10 and
    1000/40 - 1000/50 = 5; the median row the medians of those; no FLOPs (a CNN): no floor."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from common import print_cost_rows
    print_cost_rows("task", {1: [100.0, 50.0], 2: [50.0, 40.0]}, member_flops=1e9, rate=1e11)
    rows = [line.split()[1:] for line in capsys.readouterr().out.splitlines()]
    assert rows == [["1", "100.0", "50.0", "2.00", "2.00", "10.00"], ["2", "50.0", "40.0", "1.25", "1.50", "5.00"],
                    ["median", "75.0", "45.0", "1.62", "1.75", "7.50"]]
    print_cost_rows("task", {1: [100.0], 2: [50.0]})
    assert [line.split()[1:] for line in capsys.readouterr().out.splitlines()] == [
        ["1", "100.0", "50.0", "2.00", "-", "10.00"], ["median", "100.0", "50.0", "2.00", "-", "10.00"]]
