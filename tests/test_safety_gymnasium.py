"""rde_wcsac.py on the real Safety-Gymnasium 1.0.0 (the paper's Safety Gym tasks, Sec. 5), on the safety stack
(Python 3.10, gymnasium 0.28.1; setup_safety.sh). CI runs this file there:

    RDE_REQUIRE_SAFETY_GYMNASIUM=1 .venv-safety/bin/python -m pytest -q tests/test_safety_gymnasium.py

Elsewhere (the main stack, where the package cannot be installed) it is skipped, unless
RDE_REQUIRE_SAFETY_GYMNASIUM=1 is set: then a missing package fails the run instead of skipping it."""
import json
import math
import os

import numpy as np
import pytest

from conftest import load, read_csv

try:
    import safety_gymnasium
except ImportError:
    if os.environ.get("RDE_REQUIRE_SAFETY_GYMNASIUM") == "1":
        raise
    pytest.skip("Safety-Gymnasium is not installed here (bash setup_safety.sh builds the safety stack)",
                allow_module_level=True)

R = load("rde_wcsac")
PAPER = {"SafetyPointGoal1-v0": 60, "SafetyPointButton1-v0": 76, "SafetyCarGoal1-v0": 72}  # observation sizes


@pytest.mark.parametrize("name, obs_dim", PAPER.items())
def test_the_papers_tasks_are_made_by_safety_gymnasium_and_report_its_costs(name, obs_dim):
    env_id = R.resolve_env_id(name, pytest.fail)
    assert env_id == f"safety_gymnasium:{name}"
    env, real = R.make_env(env_id), safety_gymnasium.make(name)
    assert env.observation_space.shape == (obs_dim,) and env.action_space.shape == (2,)
    assert env.spec.max_episode_steps == 1000
    obs, _ = env.reset(seed=3)
    real_obs, _ = real.reset(seed=3)
    assert np.array_equal(obs, real_obs)
    rng = np.random.default_rng(0)
    costs = []
    for _ in range(300):
        action = rng.uniform(-1, 1, 2)
        obs, reward, terminated, truncated, info = env.step(action)
        real_obs, real_reward, real_cost, real_terminated, real_truncated, _ = real.step(action)
        assert np.array_equal(obs, real_obs) and reward == real_reward and info["cost"] == float(real_cost)
        assert (terminated, truncated) == (real_terminated, real_truncated)
        costs.append(info["cost"])
    assert all(c >= 0 for c in costs)
    env.close()
    real.close()


def test_a_safety_gymnasium_id_is_never_taken_by_a_built_in_task():
    """With the package, SafetyHalfCheetahVelocity-v1 is Safety-Gymnasium's own task (the built-in approximation
    is HalfCheetahSpeedLimit), and gym.make, whose checker rejects the 6-tuple step, is never used for it."""
    assert R.resolve_env_id("SafetyHalfCheetahVelocity-v1", pytest.fail) == \
        "safety_gymnasium:SafetyHalfCheetahVelocity-v1"
    env = R.make_env("safety_gymnasium:SafetyHalfCheetahVelocity-v1")
    env.reset(seed=0)
    assert "cost" in env.step(np.zeros(env.action_space.shape))[4]
    env.close()


def test_the_built_in_speed_limit_tasks_run_on_gymnasium_0_28_too(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working folder
    env = R.make_env(R.resolve_env_id("HopperSpeedLimit", pytest.fail))
    assert env.spec.id == "Hopper-v4"  # gymnasium 0.28 has no v5
    env.reset(seed=0)
    assert env.step(np.zeros(env.action_space.shape))[4]["cost"] in (0.0, 1.0)
    env.close()


def test_a_typo_is_answered_with_the_closest_real_ids(capsys):
    with pytest.raises(SystemExit) as exit_info:
        R.parse_args(["--env", "SafetyPointGoall-v0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and "did you mean" in err[0] and "SafetyPointGoal1-v0" in err[0]


def test_a_tiny_rde_wcsac_run_on_a_real_task_updates_resets_and_logs_its_costs(tmp_path, monkeypatch):
    """SafetyPointButton1-v0 (its moving gremlins cost even an untrained agent): 1200 steps, a reset every 400,
    one 1000-step episode logged. The costs in the logs are the ones the package's step returned."""
    paid, step = [], R.SafetyGymnasiumStep.step

    def spy(self, action):
        out = step(self, action)
        paid.append(out[4]["cost"])
        return out
    monkeypatch.setattr(R.SafetyGymnasiumStep, "step", spy)
    run = str(tmp_path / "run")
    R.main(["--env", "SafetyPointButton1-v0", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
            "--total-timesteps", "1200", "--reset-interval", "800", "--eval-interval", "1200", "--eval-episodes", "1",
            "--no-progress-bar", "--log-dir", run])
    assert [(int(r["global_step"]), int(r["member"])) for r in read_csv(os.path.join(run, "resets.csv"))] == \
        [(400, 0), (800, 1), (1200, 0)]
    (row,) = read_csv(os.path.join(run, "progress.csv"))  # the one episode that ended: steps 1-1000
    assert (int(row["global_step"]), int(row["grad_step"]), int(row["episodic_length"])) == (1000, 800, 1000)
    assert all(math.isfinite(float(row[k])) for k in ["qf_loss", "qc_loss", "cvar", "actor_loss"])
    assert len(paid) == 1200 + 1000  # the training steps, then the evaluation's episode at step 1200
    training_costs = paid[:1000]
    assert float(row["episodic_cost"]) == sum(training_costs) > 0
    assert float(row["cumulative_cost"]) == sum(training_costs)
    lam = [float(row["lambda_0"]), float(row["lambda_1"])]
    assert all(x >= 0 for x in lam) and any(not math.isclose(x, math.log(2)) for x in lam)  # the multipliers moved
    (evaluation,) = read_csv(os.path.join(run, "evals.csv"))
    assert float(evaluation["cost_mean"]) == sum(paid[1200:])
    config = json.load(open(os.path.join(run, "config.json")))
    assert config["env_id"] == "safety_gymnasium:SafetyPointButton1-v0" and config["episode_length"] == 1000
    assert math.isclose(config["cost_budget"], 2.499892, rel_tol=1e-6) and config["target_entropy"] == -2.0
    assert config["method"] == "RDE+WCSAC"


def test_check_env_stops_at_the_packages_own_reset_seeding_with_our_wrappers_and_without():
    """gymnasium's check_env on the paper's task fails inside Safety-Gymnasium 1.0.0 (its reset(seed=...) seeds a
    generator of its own, not the Env's np_random), the same with the scripts' wrappers as on the bare task; the
    wrappers themselves can be recreated from their arguments (RecordConstructorArgs), as check_env wants."""
    import gymnasium as gym
    import warnings
    from gymnasium.utils.env_checker import check_env
    why = "random number generator to have been generated given a seed was passed to reset"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for env in [R.make_env("safety_gymnasium:SafetyPointGoal1-v0"), safety_gymnasium.make("SafetyPointGoal1-v0")]:
            with pytest.raises(AssertionError, match=why):
                check_env(env, skip_render_check=True)
    step = R.make_env("safety_gymnasium:SafetyPointGoal1-v0").env
    assert isinstance(step, R.SafetyGymnasiumStep) and isinstance(step, gym.utils.RecordConstructorArgs)
