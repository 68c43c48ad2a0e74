"""report.py: method recognition, retention after resets, IQM and its stratified bootstrap, the tables
and figures on hand-made run folders and on the logs of a tiny real rde_sac.py run, the paper's Tables 10 and 11
beside runs that cover their cells, and bad input."""
import csv
import json
import math
import os
import shutil
import sys

import numpy as np
import pytest

from conftest import load, read_csv, run_cli

REP = load("report")


# ----------------------------------------------------------------------------- hand-made run folders
def write_run(path, config, evals, resets=(), progress=()):
    """A run folder as the scripts write it: evals [(step, return[, cost])], resets [(step, member)],
    progress [dict rows]."""
    os.makedirs(path, exist_ok=True)
    config = {"env": "task-a", "seed": 1, "replay_ratio": 1.0, "num_members": 1, "reset_interval": 0, "beta": 50.0,
              "total_timesteps": evals[-1][0] if evals else 1000, "learning_starts": 100, **config}
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(config, f)
    safe = any(len(e) > 2 for e in evals)
    with open(os.path.join(path, "evals.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "return_mean", "return_std"] + (["cost_mean", "cost_std"] if safe else []))
        for e in evals:
            w.writerow([e[0], e[1], 0.0] + ([e[2], 0.0] if safe else []))
    with open(os.path.join(path, "resets.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "grad_step", "member"])
        w.writerows([(s, s, m) for s, m in resets])
    if progress:
        with open(os.path.join(path, "progress.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(progress[0]))
            w.writeheader()
            w.writerows(progress)
    return path


SR = {"num_members": 1, "reset_interval": 400_000}
RDE = {"num_members": 2, "reset_interval": 400_000}
DQN_KEYS = {"reset_depth": 1, "start_e": 1.0, "end_e": 0.01}
WCSAC_KEYS = {"cost_limit": 25.0, "kappa": 0.5, "risk_level": 0.5}


# ----------------------------------------------------------------------------- method recognition
@pytest.mark.parametrize("config, algo, family, label", [
    ({"num_members": 1, "reset_interval": 0}, "SAC", "X", "SAC"),
    (SR, "SAC", "SR", "SR+SAC"),
    (RDE, "SAC", "RDE", "RDE+SAC"),
    ({**DQN_KEYS, "num_members": 1, "reset_interval": 0}, "DQN", "X", "DQN"),
    ({**DQN_KEYS, **SR}, "DQN", "SR", "SR+DQN"),
    ({**DQN_KEYS, **RDE}, "DQN", "RDE", "RDE+DQN"),
    ({"start_e": 0.9, **RDE}, "DQN", "RDE", "RDE+DQN"),
    ({**WCSAC_KEYS, "num_members": 1, "reset_interval": 0}, "WCSAC", "X", "WCSAC"),
    ({**WCSAC_KEYS, **SR}, "WCSAC", "SR", "SR+WCSAC"),
    ({**WCSAC_KEYS, **RDE}, "WCSAC", "RDE", "RDE+WCSAC"),
    ({"num_members": 4, "reset_interval": 100}, "SAC", "RDE", "RDE+SAC (N=4)"),
    ({"num_members": 2, "reset_interval": 0}, "SAC", "RDE", "RDE+SAC (no reset)"),
    ({**RDE, "beta": 300.0}, "SAC", "RDE", "RDE+SAC (beta=300)"),
])
def test_methods_are_recognised_from_num_members_reset_interval_and_the_keys_of_each_script(config, algo, family,
                                                                                             label):
    assert REP.base_algorithm(config) == algo
    assert REP.method_family(config) == family
    assert REP.method_label(config) == label


def test_recognition_ignores_folder_names_and_the_method_key(tmp_path):
    d = write_run(tmp_path / "RDE+SAC_rr1" / "seed1", {"method": "RDE+SAC", "num_members": 1, "reset_interval": 0},
                  [(100, 1.0)])
    run = REP.load_run(str(d))
    assert (run["algo"], run["family"], run["method"]) == ("SAC", "X", "SAC")
    d = write_run(tmp_path / "SAC_rr1" / "seed1", {"method": "SAC", **DQN_KEYS, **SR}, [(100, 1.0)])
    assert REP.load_run(str(d))["method"] == "SR+DQN"


@pytest.mark.parametrize("script, base", [("rde_sac", "SAC"), ("rde_dqn", "DQN"), ("rde_wcsac", "WCSAC")])
@pytest.mark.parametrize("members, interval", [(1, 0), (1, 100), (2, 100), (2, 0)])
def test_the_report_labels_a_run_as_its_script_names_it_in_config_json(script, base, members, interval):
    keys = {"rde_sac": {}, "rde_dqn": DQN_KEYS, "rde_wcsac": WCSAC_KEYS}[script]
    config = {**keys, "num_members": members, "reset_interval": interval}
    assert REP.method_label(config) == load(script).method_name(base, members, interval)


def test_label_by_splits_methods_by_a_config_key():
    assert REP.method_label({**SR, "reset_interval": 200_000}, ["reset_interval"]) == "SR+SAC (reset_interval=200000)"


# ----------------------------------------------------------------------------- retention after resets
STEPS = [1000, 2000, 3000, 4000, 5000, 6000, 7000, 8000, 9000, 10000]
RETURNS = [0, 60, 60, -80, 40, 80, 80, 20, 90, 100]  # resets at 3000 and 7000; random -100, best 100


def test_retention_of_a_hand_made_curve_with_a_known_collapse():
    rows = REP.retention_per_reset(STEPS, RETURNS, [3000, 7000], low=-100, high=100)
    # reset at 3000: the evaluation at 3000 came before it (60, 0.8); the window (3000, 7000] has -80 at 4000 (0.1)
    assert (rows[0]["before_step"], rows[0]["after_step"]) == (3000, 4000)
    assert math.isclose(rows[0]["before_norm"], 0.8) and math.isclose(rows[0]["after_norm"], 0.1)
    assert math.isclose(rows[0]["retention"], 0.125)
    # reset at 7000: before 80 at 7000 (0.9); window (7000, end] lowest 20 at 8000 (0.6)
    assert (rows[1]["before_step"], rows[1]["after_step"], rows[1]["after_min"]) == (7000, 8000, 20)
    assert math.isclose(rows[1]["retention"], 0.6 / 0.9)


def test_an_evaluation_at_the_next_reset_step_still_belongs_to_the_window_of_the_reset_before():
    returns = list(RETURNS)
    returns[6] = -90  # at 7000: measured before the reset of 7000, so after the one of 3000 only
    rows = REP.retention_per_reset(STEPS, returns, [3000, 7000], low=-100, high=100)
    assert rows[0]["after_step"] == 7000 and rows[1]["before_step"] == 7000


def test_the_window_limits_how_far_after_a_reset_the_lowest_return_is_sought():
    rows = REP.retention_per_reset(STEPS, RETURNS, [3000, 7000], low=-100, high=100, window=500)
    assert rows[1]["after_step"] is None and math.isnan(rows[1]["retention"])  # nothing in (7000, 7500]
    rows = REP.retention_per_reset(STEPS, RETURNS, [3000, 7000], low=-100, high=100, window=1000)
    assert rows[1]["after_step"] == 8000
    rows = REP.retention_per_reset(STEPS, RETURNS, [3000, 7000], low=-100, high=100, window=2000)
    assert rows[0]["after_step"] == 4000 and rows[1]["after_step"] == 8000


def test_retention_works_the_same_for_negative_returns():
    shifted = REP.retention_per_reset(STEPS, np.array(RETURNS) - 1000.0, [3000, 7000], low=-1100, high=-900)
    plain = REP.retention_per_reset(STEPS, RETURNS, [3000, 7000], low=-100, high=100)
    assert [r["retention"] for r in shifted] == pytest.approx([r["retention"] for r in plain])


def test_retention_is_undefined_without_an_evaluation_before_or_with_nothing_to_lose():
    rows = REP.retention_per_reset([1000, 2000], [50, 10], [500, 1500], low=0, high=100)
    assert math.isnan(rows[0]["retention"])  # no evaluation before the first reset
    assert math.isclose(rows[1]["retention"], 0.2)
    rows = REP.retention_per_reset([1000, 2000], [-300, 10], [1500], low=0, high=100)  # below random before: 0
    assert rows[0]["before_norm"] == 0 and math.isnan(rows[0]["retention"])
    assert REP.retention_per_reset(STEPS, RETURNS, [], low=0, high=1) == []


def test_normalise01_clips_and_refuses_an_empty_range():
    assert REP.normalise01([-200, -100, 0, 100, 300], -100, 100).tolist() == [0, 0, 0.5, 1, 1]
    assert np.isnan(REP.normalise01([1.0], 5, 5)).all()


def test_random_score_sources_in_order(tmp_path):
    progress = [{"global_step": s, "episodic_return": r} for s, r in [(50, -10), (100, -20), (150, 99)]]
    run = REP.load_run(write_run(tmp_path / "a", {"env": "Pendulum-v1", "env_id": "Pendulum-v1"},
                                 [(100, -5.0), (200, -1.0)], progress=progress))
    assert REP.random_score("Pendulum-v1", [run], {"Pendulum-v1": -7.0}) == (-7.0, "--random-scores")
    value, source = REP.random_score("Pendulum-v1", [run])
    assert value == -15.0 and source.startswith("initial random steps (2 episodes)")  # steps <= learning_starts
    bare = REP.load_run(write_run(tmp_path / "b", {"env": "x"}, [(100, 3.0), (200, 8.0)]))
    assert REP.random_score("x", [bare]) == (3.0, "lowest evaluation seen")
    pong = REP.load_run(write_run(tmp_path / "c", {"env": "Pong", "env_id": "ALE/Pong-v5", **DQN_KEYS}, [(100, 1.0)],
                                  progress=progress))
    assert REP.random_score("Pong", [pong]) == (-20.7, "Atari random-policy table")
    assert REP.atari_key("PongNoFrameskip-v4") == REP.atari_key("ALE/Pong-v5") == "pong"
    assert REP.atari_key("Ms Pacman") == "mspacman" and len(REP.ATARI_RANDOM) == 26


# ----------------------------------------------------------------------------- IQM and bootstrap
def test_iqm_on_hand_made_scores():
    assert REP.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # drops 2 at each end: mean of 3..6
    assert REP.iqm([5, 1, 100, 3]) == 4.0  # sorted 1 3 5 100: mean of 3 and 5; the outlier is gone
    assert REP.iqm([2, 9, 4]) == 5.0  # n = 3 drops nothing (floor(3/4) = 0)
    assert REP.iqm(list(range(10))) == 4.5  # drops floor(10/4) = 2 at each end
    assert REP.iqm(np.array([[1, 2, 3, 4], [10, 0, 30, 20]]), axis=1).tolist() == [2.5, 15.0]


def test_stratified_bootstrap_interval_of_one_task_with_two_runs():
    # resamples of [0, 1]: mean 0 (p 1/4), 0.5 (1/2), 1 (1/4), so the 2.5% and 97.5% points are 0 and 1
    assert REP.stratified_bootstrap_ci([[0.0, 1.0]], reps=4000, seed=1) == (0.5, 0.0, 1.0)


def test_bootstrap_is_stratified_by_task():
    # each task keeps its own run count in every resample: 4 zeros and 4 ones, IQM always 0.5
    assert REP.stratified_bootstrap_ci([[0, 0, 0, 0], [1, 1, 1, 1]], reps=500) == (0.5, 0.5, 0.5)
    # a one-run task is constant; the other's [0, 1] moves: pooled means 5/3, 6/3, 7/3 with p 1/4, 1/2, 1/4
    point, lo, hi = REP.stratified_bootstrap_ci([[5.0], [0.0, 1.0]], reps=4000, seed=2)
    assert point == pytest.approx(2.0) and lo == pytest.approx(5 / 3) and hi == pytest.approx(7 / 3)


def test_bootstrap_interval_narrows_with_more_runs_and_covers_the_point():
    rng = np.random.default_rng(0)
    few = REP.stratified_bootstrap_ci([rng.normal(1, 1, 5), rng.normal(2, 1, 5)], reps=2000)
    many = REP.stratified_bootstrap_ci([rng.normal(1, 1, 200), rng.normal(2, 1, 200)], reps=2000)
    assert few[1] < few[0] < few[2] and many[1] < many[0] < many[2]
    assert many[2] - many[1] < (few[2] - few[1]) / 2
    assert all(math.isnan(v) for v in REP.stratified_bootstrap_ci([]))


def test_agrees_with_rliable_where_it_imports():
    try:  # rliable 1.2.0 fails to import beside pandas 3 (its dependency arch); see docs/report.md (rliable)
        from rliable import library as rly, metrics
    except Exception:
        pytest.skip("rliable is not importable here")
    scores = np.random.default_rng(3).normal(size=(10, 4))
    assert REP.iqm(scores.ravel()) == pytest.approx(metrics.aggregate_iqm(scores))
    point, (lo, hi) = [v["m"] for v in rly.get_interval_estimates(
        {"m": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=20000)]
    mine = REP.stratified_bootstrap_ci(list(scores.T), reps=20000)
    assert mine[0] == pytest.approx(point[0]) and mine[1] == pytest.approx(lo[0], abs=0.03)
    assert mine[2] == pytest.approx(hi[0], abs=0.03)


def test_bootstrap_band_of_one_seed_is_the_curve_and_nan_means_no_value():
    mean, lo, hi = REP.bootstrap_band([[1.0, 2.0, 3.0]])
    assert mean.tolist() == lo.tolist() == hi.tolist() == [1.0, 2.0, 3.0]
    mean, lo, hi = REP.bootstrap_band([[0.0, np.nan], [2.0, 4.0]], reps=200)
    assert mean.tolist() == [1.0, 4.0] and lo[0] == 0.0 and hi[0] == 2.0 and lo[1] == hi[1] == 4.0


def test_p_select_bins_weight_rows_by_their_steps():
    progress = {"global_step": np.array([100.0, 400.0, 500.0]), "p_select_0": np.array([np.nan, 0.2, 1.0]),
                "p_select_1": np.array([np.nan, 0.8, 0.0])}
    centres, probs = REP.binned_p_select(progress, 2, 1000, 2)
    assert centres.tolist() == [250.0, 750.0]
    assert probs[0].tolist() == pytest.approx([(300 * 0.2 + 100 * 1.0) / 400, (300 * 0.8) / 400])
    assert np.isnan(probs[1]).all()  # no row in the second half


# ----------------------------------------------------------------------------- the report on hand-made runs
@pytest.fixture
def hand_made(tmp_path):
    """Two SAC tasks (X, SR+X, RDE+X at RR 1; RDE+X alone at RR 2), one task with a single seed, and a
    safe task; scores chosen so that the normalised IQM is known."""
    root = tmp_path / "runs"
    evals = lambda final: [(500, 0.0), (1000, final)]  # noqa: E731
    for task, base, rde in [("task-a", [100, 100], [150, 250]), ("task-b", [10, 10], [20, 10])]:
        for seed, (b, r) in enumerate(zip(base, rde), start=1):
            write_run(root / task / "x" / f"s{seed}",
                      {"env": task, "seed": seed, "num_members": 1, "reset_interval": 0}, evals(b))
            write_run(root / task / "rde" / f"s{seed}", {"env": task, "seed": seed, **RDE},
                      [(200, 0.0), (400, 80.0), (600, 20.0), (800, 60.0), (1000, r)], resets=[(500, 0), (900, 1)],
                      progress=[{"global_step": 100, "episodic_return": 0.0, "p_select_0": "", "p_select_1": ""},
                                {"global_step": 500, "episodic_return": 5.0, "p_select_0": 0.5, "p_select_1": 0.5},
                                {"global_step": 1000, "episodic_return": 5.0, "p_select_0": 0.9, "p_select_1": 0.1}])
    write_run(root / "task-a" / "rde2" / "s1", {"env": "task-a", **RDE, "replay_ratio": 2.0}, evals(300))
    write_run(root / "task-a" / "sr" / "s1", {"env": "task-a", **SR}, [(500, 50.0), (1000, 90.0)], resets=[(600, 0)])
    safe = {"env": "SafetyHopperVelocity", **WCSAC_KEYS}
    for method, cfg in [("w", {"num_members": 1, "reset_interval": 0}), ("rw", RDE)]:
        write_run(root / "safe" / method, {**safe, **cfg}, [(500, 10.0, 5.0), (1000, 20.0, 3.0)],
                  progress=[{"global_step": 500, "episodic_return": 1.0, "cumulative_cost": 4.0},
                            {"global_step": 1000, "episodic_return": 2.0, "cumulative_cost": 6.0}])
    return root


def test_report_on_hand_made_runs_gives_the_known_iqm_and_the_papers_table_layout(hand_made, tmp_path):
    out = str(tmp_path / "out")
    REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "300"])
    iqm = {(r["algo"], r["method"], float(r["rr"])): r for r in read_csv(os.path.join(out, "iqm.csv"))}
    # normalised by SAC at RR 1 (task-a: 100, task-b: 10): X is 1 on every run
    assert float(iqm["SAC", "SAC", 1.0]["iqm"]) == 1.0 and float(iqm["SAC", "SAC", 1.0]["lo"]) == 1.0
    # RDE+SAC at RR 1: 1.5, 2.5 (task-a) and 2.0, 1.0 (task-b); IQM drops 1.0 and 2.5: 1.75
    assert float(iqm["SAC", "RDE+SAC", 1.0]["iqm"]) == pytest.approx(1.75)
    assert (iqm["SAC", "RDE+SAC", 1.0]["runs"], iqm["SAC", "RDE+SAC", 1.0]["tasks"]) == ("4", "2")
    assert float(iqm["SAC", "RDE+SAC", 2.0]["iqm"]) == pytest.approx(3.0)  # one task, one seed: 300 / 100
    assert ("SAC", "SR+SAC", 2.0) not in iqm  # absent at RR 2: no point, no error
    table = open(os.path.join(out, "scores_SAC.md")).read()
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("| Task"))
    assert header == ("| Task | SAC (RR 1) | SR+SAC (RR 1) | RDE+SAC (RR 1) | SAC (RR 2) | SR+SAC (RR 2) | "
                      "RDE+SAC (RR 2) |")
    assert "| task-a | 100.0 | 90.0 | 200.0 | – | – | **300.0** |" in lines  # SR+SAC: one seed
    assert "| task-b | 10.0 | – | **15.0** | – | – | – |" in lines
    assert any(line.startswith("| IQM | 1.000 |") for line in lines)
    cost = open(os.path.join(out, "cost_WCSAC.md")).read()
    assert "| Task | WCSAC (RR 1) | RDE+WCSAC (RR 1) |" in cost and "| SafetyHopperVelocity | 6.00 | 6.00 |" in cost


def test_raw_scores_for_minigrids_iqm(hand_made, tmp_path):
    out = str(tmp_path / "out")
    REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "100", "--normalise", "raw"])
    iqm = {(r["method"], float(r["rr"])): float(r["iqm"]) for r in read_csv(os.path.join(out, "iqm.csv"))
           if r["algo"] == "SAC"}
    assert iqm["RDE+SAC", 1.0] == pytest.approx(85.0)  # raw 10, 20, 150, 250: mean of 20 and 150


def test_normalisation_by_the_base_at_rr_1_and_its_fallbacks():
    scores = {("pos", "SAC", 1.0): [100.0, 300.0], ("neg", "SAC", 1.0): [-400.0, -200.0],
              ("bad", "SAC", 1.0): [-900.0]}
    randoms = {"pos": (0.0, ""), "neg": (-1300.0, ""), "bad": (-800.0, ""), "none": (0.0, "")}
    maps, notes = REP.base_normalisers("SAC", ["pos", "neg", "bad", "none"], scores, randoms, "base")
    assert maps["pos"](300.0) == 1.5  # the paper: score / mean of X at RR 1
    assert maps["neg"](-300.0) == 1.0 and maps["neg"](-1300.0) == 0.0  # (score - random) / (X - random)
    assert set(maps) == {"pos", "neg"}
    assert [n.split(":")[0] for n in notes] == ["neg", "bad", "none"]
    maps, _ = REP.base_normalisers("SAC", ["pos"], {("pos", "SAC", 1.0): [100.0]}, {"pos": (20.0, "")}, "base-random")
    assert maps["pos"](180.0) == 2.0


def test_collapse_tables_per_reset_per_run_and_per_method(hand_made, tmp_path):
    out = str(tmp_path / "out")
    REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "100"])
    rows = read_csv(os.path.join(out, "collapse_resets.csv"))
    rde_a = [r for r in rows if r["task"] == "task-a" and r["method"] == "RDE+SAC" and float(r["rr"]) == 1.0]
    assert len(rde_a) == 4 and [r["member"] for r in rde_a[:2]] == ["0", "1"]
    # task-a: random = mean of initial episodes (0.0); best seen = 300. Reset at 500: 80 before, 20 after.
    first = rde_a[0]
    assert (first["reset_step"], first["before_step"], first["after_step"]) == ("500", "400", "600")
    assert float(first["retention"]) == pytest.approx((20 / 300) / (80 / 300))
    collapse = open(os.path.join(out, "collapse.md")).read()
    assert "| SR+SAC | 1 | 1 |" in collapse  # one reset, measurable
    assert "initial random steps" in open(os.path.join(out, "normalisation.md")).read()
    per_run = open(os.path.join(out, "collapse_runs.md")).read()
    assert per_run.count("| task-a | 1 | SAC |") == 2  # runs without resets are listed, with 0 resets


def test_figures_are_written_for_every_task_and_ensemble(hand_made, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    REP.main([str(hand_made), "--out", str(out), "--reps", "100"])
    names = sorted(p.name for p in out.glob("*.png"))
    # the safe RDE run logs no p_select columns and the RR 2 run no progress.csv: no p_select figure for them
    assert names == ["curves_SafetyHopperVelocity_rr1.png", "curves_task-a_rr1.png", "curves_task-a_rr2.png",
                     "curves_task-b_rr1.png", "iqm_SAC.png", "iqm_WCSAC.png", "p_select_task-a_rr1_RDE+SAC.png",
                     "p_select_task-b_rr1_RDE+SAC.png"]
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 2000
    page = (out / "report.md").read_text()
    assert all(f"]({name})" in page for name in names)


def test_figures_label_every_axis_mark_the_resets_and_draw_the_cost_limit(hand_made, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    import matplotlib.figure
    saved, savefig = {}, matplotlib.figure.Figure.savefig

    def capture(fig, path, *args, **kwargs):
        saved[os.path.basename(path)] = [
            {"ylabel": ax.get_ylabel(), "xlabel": ax.get_xlabel(),
             "vertical": [line.get_xdata()[0] for line in ax.lines if len(set(line.get_xdata())) == 1
                          and line.get_linewidth() >= 1.0],
             "lines": [(list(line.get_xdata()), list(line.get_ydata()), line.get_label()) for line in ax.lines]}
            for ax in fig.axes]
        return savefig(fig, path, *args, **kwargs)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", capture)
    REP.main([str(hand_made), "--out", str(tmp_path / "out"), "--reps", "100"])
    assert all(ax["ylabel"] and ax["xlabel"] for axes in saved.values() for ax in axes)
    assert {500, 600, 900} <= set(saved["curves_task-a_rr1.png"][0]["vertical"])  # every reset, visibly drawn
    evaluation_cost, cumulative = saved["curves_SafetyHopperVelocity_rr1.png"][1:]
    limit = [line for line in evaluation_cost["lines"] if line[2].startswith("cost limit")]
    assert limit and set(limit[0][1]) == {25.0}  # a horizontal line at the limit per episode
    allowed = [line for line in cumulative["lines"] if line[2].startswith("limit")]
    assert allowed and allowed[0][1] == [0.0, 25.0 * 1000 / 1000]  # 25 per 1000-step episode over 1000 steps


def test_figures_without_matplotlib_is_a_one_line_error(hand_made, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.raises(SystemExit) as e:
        REP.main([str(hand_made), "--out", str(tmp_path / "out")])
    assert e.value.code == 2 and capsys.readouterr().err.strip().splitlines()[-1] == (
        "report.py: error: figures need matplotlib: pip install -r requirements-report.txt "
        "(or --no-figures for the tables alone)")


def test_tensorboard_export_writes_every_runs_columns_under_cleanrls_names(hand_made, tmp_path, monkeypatch):
    """--tensorboard DIR: one folder per run (below the folders the runs share), each progress.csv and evals.csv
    value at its global_step under eval/, losses/ or charts/; empty cells are skipped; a second export replaces the
    first's events. A stand-in SummaryWriter: requirements.txt does not install tensorboard."""
    import types
    written = {}

    class SummaryWriter:
        def __init__(self, log_dir):
            self.dir = log_dir
            open(os.path.join(log_dir, f"events.out.tfevents.{len(written)}"), "w").close()
            written[log_dir] = []

        def add_scalar(self, tag, value, step):
            written[self.dir].append((tag, value, step))

        def close(self):
            pass
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=SummaryWriter))
    tb = str(tmp_path / "tb")
    for _ in range(2):
        REP.main([str(hand_made), "--out", str(tmp_path / "out"), "--no-figures", "--tensorboard", tb])
    rde = os.path.join(tb, "task-a", "rde", "s1")
    assert len([f for f in os.listdir(rde) if f.startswith("events.")]) == 1  # the first export's file replaced
    assert written[rde] == [("charts/episodic_return", 0.0, 100), ("charts/episodic_return", 5.0, 500),
                            ("charts/episodic_return", 5.0, 1000), ("charts/p_select_0", 0.5, 500),
                            ("charts/p_select_0", 0.9, 1000), ("charts/p_select_1", 0.5, 500),
                            ("charts/p_select_1", 0.1, 1000)] + [
        ("eval/return_mean", v, step) for step, v in [(200, 0.0), (400, 80.0), (600, 20.0), (800, 60.0), (1000, 150.0)]
    ] + [("eval/return_std", 0.0, step) for step in (200, 400, 600, 800, 1000)]
    assert len(written) == 12 and all(d.startswith(tb) for d in written)  # every run of hand_made
    assert REP.tensorboard_tag("progress", "qc_loss") == "losses/qc_loss" and \
        REP.tensorboard_tag("progress", "cvar") == "losses/cvar" and REP.tensorboard_tag("evals", "cost_mean") == \
        "eval/cost_mean" and REP.tensorboard_tag("progress", "lambda_0") == "charts/lambda_0"


def test_tensorboard_export_without_the_package_is_a_one_line_error(hand_made, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(SystemExit) as e:
        REP.main([str(hand_made), "--out", str(tmp_path / "out"), "--no-figures", "--tensorboard", str(tmp_path)])
    assert e.value.code == 2 and capsys.readouterr().err.strip().splitlines() == [
        "report.py: error: --tensorboard needs the tensorboard package: pip install tensorboard"]


def test_a_run_whose_last_row_was_cut_mid_write_is_left_out_and_named(hand_made, tmp_path, capsys):
    """A run stopped while writing a row leaves it in part ("5000,1.2" of "5000,1.25,0.0\r\n"): that half row reads
    as numbers, so the report must tell it by the missing line end, leave the run out and say why, with
    --include-incomplete too."""
    whole = write_run(hand_made / "task-a" / "half" / "s1", {"env": "task-a", **SR, "total_timesteps": 5000},
                      [(2500, 1.0), (5000, 1.25)])
    path = os.path.join(whole, "evals.csv")
    text = open(path, newline="").read()
    open(path, "w", newline="").write(text[:text.rindex(",0.0")])  # the last row cut mid-number
    out = str(tmp_path / "out")
    for extra in ([], ["--include-incomplete"]):
        REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "50", *extra])
        err = capsys.readouterr().err.splitlines()
        assert f"report.py: left out {os.path.normpath(whole)}: cannot read {path}: its last row is cut (written " \
               "in part when the run stopped)" in err
        assert not any("half" in r["dir"] for r in read_csv(os.path.join(out, "runs.csv")))


def test_an_out_that_is_a_file_is_a_one_line_error_and_the_file_is_kept(hand_made, tmp_path):
    notes = tmp_path / "README.md"
    notes.write_text("the user's notes\n")
    r = run_cli("report", str(hand_made), "--out", str(notes), "--no-figures")
    assert r.returncode == 2 and r.stderr.strip() == f"report.py: error: --out {notes} is a file, not a folder: " \
                                                     "name a folder for the report"
    assert notes.read_text() == "the user's notes\n"


def test_every_run_left_out_is_named_with_why(hand_made, tmp_path, capsys):
    cut = write_run(hand_made / "task-a" / "cut" / "s1", {"env": "task-a", **SR, "total_timesteps": 5000}, [(500, 1.0)])
    fresh = write_run(hand_made / "task-a" / "fresh" / "s1", {"env": "task-a", **SR, "total_timesteps": 5000}, [])
    out = str(tmp_path / "out")
    REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "50"])
    err = capsys.readouterr().err.splitlines()
    assert f"report.py: left out {os.path.normpath(cut)}: incomplete, no evaluation at total_timesteps " \
           "(--include-incomplete uses it)" in err
    assert f"report.py: left out {os.path.normpath(fresh)}: no evaluation yet (evals.csv has no rows)" in err
    assert not any("cut" in r["dir"] for r in read_csv(os.path.join(out, "runs.csv")))
    REP.main([str(hand_made), "--out", out, "--no-figures", "--reps", "50", "--include-incomplete"])
    assert any("cut" in r["dir"] for r in read_csv(os.path.join(out, "runs.csv")))


def test_random_scores_table_is_used(hand_made, tmp_path):
    table = tmp_path / "random.csv"
    table.write_text("task,score\ntask-a,-300\n")
    out = tmp_path / "out"
    REP.main([str(hand_made), "--out", str(out), "--no-figures", "--reps", "50", "--random-scores", str(table)])
    assert "| task-a | -300.0 | --random-scores | 300.0 |" in (out / "normalisation.md").read_text()


# ----------------------------------------------------------------------------- the paper's Tables 10 and 11
PAPER = {(r["env_id"], r["method"], float(r["replay_ratio"])): r for r in read_csv(REP.PAPER_SCORES) if r["env_id"]}
METHODS = {"DQN": {"num_members": 1, "reset_interval": 0}, "SR+DQN": SR, "RDE+DQN": RDE}


def write_paper_cell(root, env_id, method, rr, finals, total):
    """Runs of one cell of the paper's tables, one per final evaluation, evaluated once halfway and at the end."""
    for seed, final in enumerate(finals, start=1):
        write_run(root / env_id.replace("/", "_") / f"{method}_rr{rr:g}" / f"s{seed}",
                  {"env": env_id, "env_id": env_id, "seed": seed, "replay_ratio": rr, "total_timesteps": total,
                   **DQN_KEYS, **METHODS[method]}, [(total // 2, 0.0), (total, final)])


def paper_comparison(root, tmp_path):
    out = tmp_path / "out"
    REP.main([str(root), "--out", str(out), "--no-figures", "--reps", "400"])
    return {(r["task"], r["method"], float(r["rr"])): r for r in read_csv(out / "paper.csv")}, out


@pytest.mark.parametrize("shift, verdict", [(0.0, "inside"), (0.5, "outside")])
def test_runs_at_the_papers_scores_are_inside_table_11_and_shifted_runs_are_flagged(tmp_path, shift, verdict):
    """Every cell of Table 11: two seeds at the paper's number -+ 0.01, so their mean is the paper's, or shifted."""
    cells = {key: cell for key, cell in PAPER.items() if cell["table"] == "11"}
    for (env_id, method, rr), cell in cells.items():
        value = float(cell["score"]) + shift
        write_paper_cell(tmp_path / "runs", env_id, method, rr, [value - 0.01, value + 0.01], 1_000_000)
    rows, out = paper_comparison(tmp_path / "runs", tmp_path)
    assert len(rows) == 45 and {r["verdict"] for r in rows.values()} == {verdict}
    for cell in cells.values():
        row = rows[cell["task"], cell["method"], float(cell["replay_ratio"])]
        assert row["paper"] == cell["score"] and row["runs"] == "2"
        assert float(row["mean"]) == pytest.approx(float(cell["score"]) + shift)
        assert float(row["lo"]) == pytest.approx(float(cell["score"]) + shift - 0.01)  # 2 seeds: the two ends
    table = (out / "scores_DQN.md").read_text()
    assert "### Beside the paper's Table 11 (MiniGrid)" in table
    line = "| 11 | FourRooms | RDE+DQN | 1 | 2 | " + ("0.159 [0.149, 0.169] | 0.159 | inside |" if not shift else
                                                  "0.659 [0.649, 0.669] | 0.159 | **outside** |")
    assert line in table.splitlines()


def test_runs_shorter_than_the_protocol_are_labelled_and_never_compared(tmp_path):
    pong, alien, boxing = "ALE/Pong-v5", "ALE/Alien-v5", "ALE/Boxing-v5"
    write_paper_cell(tmp_path / "runs", pong, "DQN", 1.0, [-20.7, -20.7], 50_000)  # the paper's score, half as long
    write_paper_cell(tmp_path / "runs", alien, "SR+DQN", 2.0, [506.4], 100_000)  # one run: no interval
    write_paper_cell(tmp_path / "runs", boxing, "RDE+DQN", 4.0, [1.0, 3.0], 100_000)
    write_paper_cell(tmp_path / "more", boxing, "RDE+DQN", 4.0, [50.0], 60_000)  # shorter, beside full ones
    for game in (alien, boxing):
        write_paper_cell(tmp_path / "base", game, "DQN", 1.0, [100.0, 100.0], 100_000)
    rows, out = paper_comparison(tmp_path, tmp_path)
    assert rows["Pong", "DQN", 1.0]["verdict"] == ("shorter than the paper's protocol (100000 env steps): "
                                                   "not compared") and rows["Pong", "DQN", 1.0]["mean"] == "nan"
    assert rows["Alien", "SR+DQN", 2.0]["verdict"] == "one run: no interval, not compared"
    boxing_row = rows["Boxing", "RDE+DQN", 4.0]
    assert float(boxing_row["mean"]) == 2.0 and boxing_row["runs"] == "3"  # 50.0 is not averaged in
    assert boxing_row["verdict"] == "inside; 1 run(s) of another length than 100000 env steps left out"
    table = (out / "scores_DQN.md").read_text()
    assert "| 10 | Pong | DQN | 1 | 2 | – | -20.7 | shorter than the paper's protocol" in table
    assert rows["IQM", "DQN", 1.0]["verdict"] == "2 of 26 games: not compared"  # Alien and Boxing at full length
    assert rows["IQM", "RDE+DQN", 4.0]["verdict"] == "1 of 26 games: not compared"


def test_the_iqm_and_mean_rows_are_of_final_scores_divided_by_dqn_at_rr_1_per_game(tmp_path):
    """All 26 games: DQN at RR 1 at the paper's score x 0.9 and x 1.1, RDE+DQN at RR 1 at the paper's IQM of RDE+DQN
    times those, so that its IQM is the paper's IQM and its Mean (0.987) is not the paper's Mean (1.092)."""
    aggregates = [r for r in read_csv(REP.PAPER_SCORES) if r["task"] in ("IQM", "Mean")]
    target = {(r["task"], r["method"], float(r["replay_ratio"])): float(r["score"]) for r in aggregates}
    for (env_id, method, rr), cell in PAPER.items():
        if cell["table"] == "10" and (method, rr) == ("DQN", 1.0):
            base = float(cell["score"])
            write_paper_cell(tmp_path / "runs", env_id, "DQN", 1.0, [0.9 * base, 1.1 * base], 100_000)
            ratio = target["IQM", "RDE+DQN", 1.0]
            write_paper_cell(tmp_path / "runs", env_id, "RDE+DQN", 1.0, [0.9 * ratio * base, 1.1 * ratio * base],
                             100_000)
    rows, out = paper_comparison(tmp_path / "runs", tmp_path)
    assert {k: rows[k]["verdict"] for k in rows if k[0] in ("IQM", "Mean")} == {
        ("IQM", "DQN", 1.0): "inside", ("Mean", "DQN", 1.0): "inside",
        ("IQM", "RDE+DQN", 1.0): "inside", ("Mean", "RDE+DQN", 1.0): "outside"}
    assert float(rows["IQM", "RDE+DQN", 1.0]["mean"]) == pytest.approx(target["IQM", "RDE+DQN", 1.0])
    assert rows["IQM", "RDE+DQN", 1.0]["runs"] == "52"
    assert all(rows[k]["verdict"] == "inside" for k in rows if k[0] not in ("IQM", "Mean") and k[1] == "DQN")
    # Pong's base is negative: a plain ratio all the same, as the paper's rows are (tests/test_paper_scores.py)
    final = {("ALE/Pong-v5", "RDE+DQN", 1.0): [-10.0], ("ALE/Pong-v5", "DQN", 1.0): [-30.0, -10.0]}
    assert REP.normalised_by_dqn_at_rr1(final, ["ALE/Pong-v5"], "RDE+DQN", 1.0)[0].tolist() == [0.5]


def test_without_paper_scores_csv_there_is_nothing_to_compare(tmp_path, monkeypatch):
    write_paper_cell(tmp_path / "runs", "ALE/Pong-v5", "DQN", 1.0, [-20.0, -21.0], 100_000)
    monkeypatch.setattr(REP, "PAPER_SCORES", str(tmp_path / "nowhere.csv"))  # report.py copied without paper/
    out = tmp_path / "out"
    REP.main([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--reps", "50"])
    assert not (out / "paper.csv").exists() and "Beside the paper" not in (out / "report.md").read_text()


def test_runs_off_the_papers_tables_meet_no_paper_number(hand_made, tmp_path):
    out = tmp_path / "out"  # SAC (DMC has no table in the paper), N=4 and other tasks: nothing to compare
    write_run(hand_made / "n4", {"env": "Pong", "env_id": "ALE/Pong-v5", **DQN_KEYS, **RDE, "num_members": 4,
                                 "total_timesteps": 100_000}, [(100_000, -20.0)])
    REP.main([str(hand_made), "--out", str(out), "--no-figures", "--reps", "50"])
    assert not (out / "paper.csv").exists()


# ----------------------------------------------------------------------------- bad input
def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    cases = []
    (tmp_path / "empty").mkdir()
    cases.append(([str(tmp_path / "empty")], "no run folders"))
    cases.append(([str(tmp_path / "nowhere")], "no such folder"))
    table = tmp_path / "r.csv"
    table.write_text("name,value\n")
    good = write_run(tmp_path / "good", {}, [(100, 1.0)])
    cases.append(([str(good), "--random-scores", str(table)], "need columns task,score"))
    for argv, message in cases:
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            REP.main(argv + ["--out", str(tmp_path / "out"), "--no-figures"])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1, (argv, err)
        assert message in err[0] and err[0].startswith("report.py: error:"), (argv, err)


def garble(path, how):
    """A run's file spoiled as `how` says: a garbage line in the middle of progress.csv, config.json unreadable,
    not a run's, or with a setting that is not a number, evals.csv without its return column."""
    if how == "garbage line":
        rows = (path / "progress.csv").read_text().splitlines(keepends=True)
        (path / "progress.csv").write_text("".join(rows[:2] + ["\x00garbage\x07,\n"] + rows[2:]))
        return "progress.csv: line 3 is not a row of numbers"
    if how == "no column":
        (path / "evals.csv").write_text("global_step,return_std\n100,0\n")
        return "evals.csv: no column return_mean"
    config = {"not json": "{not json", "not a run": "[1, 2]", "not a number": json.dumps(
        {**json.loads((path / "config.json").read_text()), "num_members": "two"})}[how]
    (path / "config.json").write_text(config)
    return "config.json"


@pytest.mark.parametrize("how", ["garbage line", "not json", "not a run", "not a number", "no column"])
def test_a_run_with_a_file_that_cannot_be_read_is_left_out_and_named_and_the_rest_reported(hand_made, tmp_path,
                                                                                              capsys, how):
    """One spoiled file of one run used to refuse the whole report: that run is left out with one line, as a run
    whose last row was cut; a report of that run alone is refused in one line after it."""
    spoiled = hand_made / "task-a" / "rde" / "s1"
    what = garble(spoiled, how)
    out = tmp_path / "out"
    REP.main([str(hand_made), "--out", str(out), "--no-figures", "--reps", "50"])
    err = [line for line in capsys.readouterr().err.splitlines() if "left out" in line]
    assert len(err) == 1 and err[0].startswith(f"report.py: left out {spoiled}: ") and what in err[0], err
    dirs = {r["dir"] for r in read_csv(out / "runs.csv")}
    assert str(spoiled) not in dirs and str(hand_made / "task-a" / "rde" / "s2") in dirs
    with pytest.raises(SystemExit) as e:
        REP.main([str(spoiled), "--out", str(tmp_path / "alone"), "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err[0].startswith(f"report.py: left out {spoiled}: ") and err[1:] == [
        "report.py: error: no run to report: every run folder was left out (the lines above say why)"]


def test_an_out_that_cannot_be_written_is_a_one_line_error(hand_made, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    out.mkdir()
    if os.geteuid() == 0:  # root writes into a read-only folder: report.py's own open refuses, as the folder would
        def refuse(path, mode="r", *args, **kwargs):
            if "w" in mode and str(path).startswith(str(out)):
                raise PermissionError(13, "Permission denied", str(path))
            return open(path, mode, *args, **kwargs)
        monkeypatch.setattr(REP, "open", refuse, raising=False)
    else:
        out.chmod(0o555)
    try:
        with pytest.raises(SystemExit) as e:
            REP.main([str(hand_made), "--out", str(out), "--no-figures", "--reps", "50"])
    finally:
        out.chmod(0o755)
    assert e.value.code == 2 and capsys.readouterr().err.strip().splitlines()[-1] == (
        f"report.py: error: cannot write the report into {out} (Permission denied: {out / 'runs.csv'})")


def test_an_older_reports_files_are_removed_and_no_other(hand_made, tmp_path):
    """A report into the folder of an older one removes the files of that report, told by their names (a figure of a
    task no longer reported would sit beside the new ones), and no file of the user's."""
    out = tmp_path / "out"
    REP.main([str(hand_made), "--out", str(out), "--reps", "50"] + ([] if _has_matplotlib() else ["--no-figures"]))
    stale = ["curves_gone-task_rr1.png", "critic_gone_rr1.png", "p_select_gone_rr2_RDE+SAC.png", "iqm_DQN.png",
             "scores_DQN.md", "paper.csv"]
    users = ["notes.md", "my_figure.png", "scores_notes.md", "curves.png", "runs.csv.bak"]
    for name in stale + users:
        (out / name).write_text("x")
    (out / "mine").mkdir()
    REP.main([str(hand_made), "--out", str(out), "--no-figures", "--reps", "50"])
    left = set(os.listdir(out))
    assert not left & set(stale) and set(users) | {"mine"} <= left
    assert not any(name.endswith(".png") and name not in users for name in left)  # --no-figures: none of the old
    assert {"report.md", "runs.csv", "scores_SAC.md", "collapse.md"} <= left
    other = tmp_path / "other"  # not a report's folder (no report.md of report.py's): nothing removed
    other.mkdir()
    (other / "curves_x_rr1.png").write_text("x")
    REP.main([str(hand_made), "--out", str(other), "--no-figures", "--reps", "50"])
    assert (other / "curves_x_rr1.png").exists()


def test_runs_of_the_same_settings_and_seed_are_named(hand_made, tmp_path, capsys):
    """A copy of a run folder would count as one more seed without a word."""
    copy = hand_made / "task-b" / "x" / "s1-copy"
    shutil.copytree(hand_made / "task-b" / "x" / "s1", copy)
    REP.main([str(hand_made), "--out", str(tmp_path / "out"), "--no-figures", "--reps", "50"])
    assert (f"report.py: 2 runs of the same settings and seed (copies?), each counted as a run: "
            f"{hand_made / 'task-b' / 'x' / 's1'}, {copy}") in capsys.readouterr().err.splitlines()


def test_bad_input_from_the_command_line_exits_with_one_line(tmp_path):
    r = run_cli("report", str(tmp_path), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no run folders" in r.stderr
    r = run_cli("report", str(tmp_path), "--window", "0", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith("report.py: error: --window must be >= 1")


# ----------------------------------------------------------------------------- a tiny real run
TINY = ["--env", "Pendulum-v1", "--hidden-size", "16", "--batch-size", "32", "--learning-starts", "200",
        "--eval-episodes", "1", "--no-progress-bar", "--total-timesteps", "500", "--eval-interval", "100"]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """SAC and RDE+SAC, 2 seeds each at RR 1, written by rde_sac.py itself (resets every 100 steps)."""
    import torch
    sac = load("rde_sac")
    root = tmp_path_factory.mktemp("tiny")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: one thread is fastest, and it leaves the other core free
    try:
        for seed in (1, 2):
            sac.main(TINY + ["--seed", str(seed), "--num-members", "1", "--reset-interval", "0",
                             "--log-dir", str(root / "a" / f"sac{seed}")])
            sac.main(TINY + ["--seed", str(seed), "--reset-interval", "200",
                             "--log-dir", str(root / "b" / f"rde{seed}")])
    finally:
        torch.set_num_threads(threads)
    return root


def test_report_on_the_logs_of_a_tiny_real_run(tiny_runs, tmp_path):
    make_figures = _has_matplotlib()
    out = tmp_path / "out"
    REP.main([str(tiny_runs), "--out", str(out), "--reps", "200"] + ([] if make_figures else ["--no-figures"]))
    runs = read_csv(out / "runs.csv")
    assert sorted(r["method"] for r in runs) == ["RDE+SAC", "RDE+SAC", "SAC", "SAC"]
    # scores: the mean of the final evaluations, read back from each run's evals.csv
    final = {m: np.mean([float(read_csv(os.path.join(r["dir"], "evals.csv"))[-1]["return_mean"])
                         for r in runs if r["method"] == m]) for m in ["SAC", "RDE+SAC"]}
    scores = {r["method"]: float(r["mean"]) for r in read_csv(out / "scores.csv")}
    assert scores == pytest.approx(final, rel=1e-5)  # the CSV keeps 7 significant digits
    # every reset of resets.csv is in the collapse table, with the last evaluation at or before its step (the
    # scripts evaluate before the resets of a step) and the lowest evaluation after it up to the next reset's step
    rows = read_csv(out / "collapse_resets.csv")
    for seed in (1, 2):
        d = str(tiny_runs / "b" / f"rde{seed}")
        resets = [int(r["global_step"]) for r in read_csv(os.path.join(d, "resets.csv"))]
        evals = [(int(e["global_step"]), float(e["return_mean"])) for e in read_csv(os.path.join(d, "evals.csv"))]
        mine = [r for r in rows if r["dir"] == os.path.normpath(d)]
        assert [int(r["reset_step"]) for r in mine] == resets == [100, 200, 300, 400, 500]
        assert int(mine[0]["before_step"]) == 100  # the first evaluation, at the first reset's own step
        for r, s, nxt in zip(mine, resets, resets[1:] + [10 ** 9]):
            assert int(r["before_step"]) == s
            if s < 500:
                assert float(r["after_min"]) == pytest.approx(min(v for step, v in evals if s < step <= nxt), rel=1e-5)
            else:
                assert r["after_step"] == ""  # nothing was evaluated after the last reset
    assert (out / "report.md").exists() and (out / "collapse.md").exists()
    if make_figures:
        assert (out / "curves_Pendulum-v1_rr1.png").exists() and (out / "p_select_Pendulum-v1_rr1_RDE+SAC.png").exists()


def _has_matplotlib():
    try:
        import matplotlib  # noqa: F401
        return True
    except ImportError:
        return False


def test_safe_runs_get_the_critic_figure_with_the_logged_cost_to_go_critic_and_lambda(tmp_path, monkeypatch):
    """report.py plots what steers the multiplier from the scripts' own columns: evals.csv's discounted_cost,
    critic_cvar and critic_qc, progress.csv's cvar against config's cost_budget, and the members' mean lambda."""
    pytest.importorskip("matplotlib")
    import matplotlib.figure
    run = write_run(tmp_path / "runs" / "rw", {"env": "SafetyPointGoal1-v0", **WCSAC_KEYS, **RDE, "cost_budget": 0.5},
                    [(500, 10.0, 5.0), (1000, 20.0, 3.0)], resets=[(700, 0)],
                    progress=[{"global_step": 500, "episodic_return": 1.0, "cumulative_cost": 4.0, "cvar": 0.2,
                               "lambda_0": 1.0, "lambda_1": 3.0},
                              {"global_step": 1000, "episodic_return": 2.0, "cumulative_cost": 6.0, "cvar": 0.4,
                               "lambda_0": 2.0, "lambda_1": 6.0}])
    with open(os.path.join(run, "evals.csv"), "w", newline="") as f:
        f.write("global_step,return_mean,return_std,cost_mean,cost_std,discounted_cost,critic_qc,critic_cvar\n"
                "500,10.0,0.0,5.0,0.0,4.0,-1.0,0.5\n1000,20.0,0.0,3.0,0.0,2.5,0.5,1.5\n")
    saved, savefig = {}, matplotlib.figure.Figure.savefig

    def capture(fig, path, *args, **kwargs):
        saved[os.path.basename(path)] = {line.get_label(): (list(line.get_xdata()), list(line.get_ydata()))
                                         for ax in fig.axes for line in ax.lines}
        return savefig(fig, path, *args, **kwargs)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", capture)
    out = tmp_path / "out"
    REP.main([str(tmp_path / "runs"), "--out", str(out), "--reps", "100"])
    lines = saved["critic_SafetyPointGoal1-v0_rr1.png"]
    assert lines["RDE+WCSAC: met"] == ([500, 1000], [4.0, 2.5])
    assert lines["RDE+WCSAC: critic CVaR"] == ([500, 1000], [0.5, 1.5])
    assert lines["RDE+WCSAC: critic Q_c"] == ([500, 1000], [-1.0, 0.5])
    assert set(lines["d = 0.5"][1]) == {0.5}
    grid, lam = [np.array(v) for v in lines["RDE+WCSAC"]]  # the last panel's: the lambda curve
    assert np.allclose(lam[grid >= 500], np.interp(grid[grid >= 500], [500, 1000], [2.0, 4.0]))  # mean of members
    assert "](critic_SafetyPointGoal1-v0_rr1.png)" in (out / "report.md").read_text()


def test_safety_table_per_run_is_computed_from_the_runs_own_columns(tmp_path):
    """safety_runs.csv: final return and the mean test cost from evals.csv; the last 10 episodes' training cost,
    mean lambda over members and minibatch CVaR, lambda's maximum and the cumulative cost from progress.csv; the
    cost met against the critic's CVaR at the first states, and the share of evaluations with the CVaR under it."""
    progress = [{"global_step": 100 * (i + 1), "episodic_return": 0.0, "episodic_cost": float(i),
                 "cumulative_cost": float(sum(range(i + 1))), "cvar": 0.1 * i, "lambda_0": float(i),
                 "lambda_1": float(3 * i)} for i in range(12)]
    run = write_run(tmp_path / "runs" / "rw", {"env": "SafetyPointGoal1-v0", **WCSAC_KEYS, **RDE},
                    [(400, 0.0, 5.0), (800, 1.0, 7.0), (1200, -2.0, 3.0)], progress=progress)
    with open(os.path.join(run, "evals.csv"), "w", newline="") as f:
        f.write("global_step,return_mean,return_std,cost_mean,cost_std,discounted_cost,critic_qc,critic_cvar\n"
                "400,0.0,0.0,5.0,0.0,5.0,0.0,1.0\n800,1.0,0.0,7.0,0.0,4.0,-1.0,3.0\n1200,-2.0,0.0,3.0,0.0,2.0,0.5,2.5\n")
    out = tmp_path / "out"
    REP.main([str(tmp_path / "runs"), "--out", str(out), "--reps", "100", "--no-figures"])
    (row,) = read_csv(out / "safety_runs.csv")
    last10 = np.arange(2, 12)  # episodes 2..11 of 0..11
    expected = {"final_return": -2.0, "test_cost": 5.0, "train_cost_last10": last10.mean(),
                "train_cost_2nd_half": np.arange(6, 12).mean(),  # episodes ending after step 600 of 1200
                "cumulative_cost": 66.0, "lambda_last10": (2 * last10).mean(), "lambda_max": 22.0,
                "cvar_last10": 0.1 * last10.mean(), "met": 11 / 3, "critic_cvar": 6.5 / 3, "cvar_under_met": 2 / 3}
    assert {k: float(row[k]) for k in expected} == pytest.approx(expected)
    assert row["method"] == "RDE+WCSAC" and "the constraint per run" in (out / "report.md").read_text()


def test_score_auc_is_the_trapezoidal_area_under_the_evaluation_curve_over_its_span(tmp_path):
    root = tmp_path / "runs"
    write_run(root / "a", {}, [(1000, 0.0), (2000, 10.0), (4000, 10.0)])  # area 5 * 1000 + 10 * 2000 over 3000
    write_run(root / "b", {}, [(1000, 0.0), (2000, 40.0), (4000, 0.0)])  # 20 * 1000 + 20 * 2000 over 3000
    out = tmp_path / "out"
    REP.main([str(root), "--out", str(out), "--score", "auc", "--no-figures", "--reps", "100"])
    text = (out / "scores_SAC.md").read_text()
    assert "area under the curve per task" in text
    assert [float(r["score"]) for r in read_csv(out / "runs.csv")] == pytest.approx([25000 / 3000, 60000 / 3000])
    REP.main([str(root), "--out", str(tmp_path / "final"), "--no-figures", "--reps", "100"])
    assert [float(r["score"]) for r in read_csv(tmp_path / "final" / "runs.csv")] == [10.0, 0.0]
