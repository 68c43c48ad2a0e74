import csv
import importlib
import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("MUJOCO_GL", "disable")
# Tiny networks gain nothing from intra-op threads, and on shared cores threads oversubscribe badly. The scripts
# read OMP_NUM_THREADS as a fixed count (RunLog, fit_threads), in this process and in the runs it starts.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


def load(script):
    """Import one of the top-level scripts (rde_sac, rde_dqn, rde_wcsac) as a module."""
    return importlib.import_module(script)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_cli(script, *args, cwd=None, env=None, timeout=300):
    """Run a script as a user would, in a subprocess (env: None, this process's); returns the CompletedProcess."""
    return subprocess.run([sys.executable, os.path.join(ROOT, f"{script}.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=timeout)


def run_with_hook(tmp_path, script, hook, *args):
    """A script run on the command line with `hook` as a sitecustomize.py on its PYTHONPATH: code that patches the
    process before the script starts (a full disk, a read-only folder), as a monkeypatch does in-process."""
    folder = tmp_path / "hook"
    folder.mkdir()
    (folder / "sitecustomize.py").write_text(hook)
    return run_cli(script, *args, env={**os.environ, "PYTHONPATH": str(folder)}, timeout=600)


@pytest.fixture
def tmp_run(tmp_path):
    return str(tmp_path / "run")


def unfinished(run_dir):
    """A finished run's folder made a run stopped before its last evaluation: --resume refuses a finished run."""
    path = os.path.join(run_dir, "evals.csv")
    rows = open(path).readlines()
    open(path, "w").writelines(rows[:-1])


def linear_stack(layers, k, twin=None):
    """Member k's (and twin's) layers of a batched MLP (rde_sac.py, rde_wcsac.py) as a separate nn.Linear stack
    with ReLUs, loaded with that member's weights."""
    modules = []
    for layer in layers:
        w, b = (layer.weight[k], layer.bias[k]) if twin is None else (layer.weight[k, twin], layer.bias[k, twin])
        linear = torch.nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            linear.weight.copy_(w.T)
            linear.bias.copy_(b.squeeze(0))
        modules += [linear, torch.nn.ReLU()]
    return torch.nn.Sequential(*modules[:-1])


def stop_at_the_second_checkpoint(R, flags, tmp_path, monkeypatch):
    """An uninterrupted run of script module R, and the same run stopped (Ctrl-C) as it is about to write its
    second checkpoint, so that its folder holds the first: returns both folders and the steps of the two
    checkpoints. The rows written after the first checkpoint are in the stopped run's logs, for --resume to cut."""
    whole, stopped = str(tmp_path / "whole"), str(tmp_path / "stopped")
    R.main(flags + ["--log-dir", whole])
    save, steps = R.save_checkpoint, []

    def stopped_at_the_second(path, ens, optimizers, rb, loop):
        steps.append(loop.global_step)
        if len(steps) == 2:
            raise KeyboardInterrupt
        save(path, ens, optimizers, rb, loop)

    monkeypatch.setattr(R, "save_checkpoint", stopped_at_the_second)
    with pytest.raises(SystemExit):
        R.main(flags + ["--log-dir", stopped])
    monkeypatch.undo()
    return whole, stopped, steps
