"""report.py: figures and tables from RDE run folders, laid out as the comparisons of the paper's Sec. 4.

Kim, Shin, Park, Sung, "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep Ensemble
Agents", NeurIPS 2023. Reads the run folders that rde_sac.py, rde_dqn.py and rde_wcsac.py write
(config.json, evals.csv, progress.csv, resets.csv) and writes into --out:
    curves_<task>_rr<RR>.png                evaluation return (and cost) against environment steps (Fig. 3, 6)
    p_select_<task>_rr<RR>_<method>.png     empirical selection probability of each member (Fig. 4b)
    collapse.md, collapse_resets.csv         retention of the normalised return after each reset
    iqm_<X>.png, iqm.md, scores_<X>.md       IQM with stratified-bootstrap intervals (Fig. 2), per-task tables
    paper.csv (and in scores_DQN.md)         the paper's Tables 10-11 (paper/scores.csv) beside the runs of their cells
    report.md                                all of it on one page

    python report.py runs/ --out report/
    python report.py runs/minigrid --normalise raw      # Fig. 2c: MiniGrid's IQM is of raw returns
    python report.py runs/dmc --label-by reset_interval # keeps runs with other reset intervals apart
"""
import argparse
import contextlib
import csv
import json
import math
import os
import re
import sys
import warnings

import numpy as np


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit status 2 (argparse's)
        self.exit(2, f"{self.prog}: error: {message}\n")


class ReportError(Exception):
    """Bad input (no runs, an unreadable folder or file): main prints it as one line and exits 2."""


class LeftOut(ReportError):
    """A run folder with a file that cannot be read (a row cut mid-write or garbled, config.json unreadable or not a
    run's): that run is left out, named, and the others are reported."""


def parse_args(argv=None):
    p = Parser(prog="report.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("paths", nargs="+", help="run folders, or folders searched (at any depth) for run folders")
    p.add_argument("--out", default="report", help="folder the figures and tables are written into")
    p.add_argument("--window", type=int, default=None,
                   help="env steps after a reset in which the lowest evaluation counts; the window also ends at "
                        "the next reset (None: it ends there alone)")
    p.add_argument("--random-scores", default=None,
                   help="CSV with columns task,score: a random policy's return per task (overrides the other sources)")
    p.add_argument("--normalise", choices=["base", "base-random", "raw"], default="base",
                   help="IQM scores: divided by the base algorithm X at RR 1 (Fig. 2a-b), (score - random) / "
                        "(X at RR 1 - random), or raw returns (Fig. 2c, MiniGrid)")
    p.add_argument("--last-evals", type=int, default=1, help="a run's score is the mean of its last K evaluations")
    p.add_argument("--score", choices=["final", "auc"], default="final",
                   help="a run's score: its final evaluations (--last-evals), or the area under its evaluation curve "
                        "divided by the steps it spans (its mean return over the run, trapezoidal)")
    p.add_argument("--collapse-below", type=float, default=0.5, help="a reset whose retention is below this collapsed")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (bands and intervals)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--bins", type=int, default=100, help="time bins of the p_select figures")
    p.add_argument("--label-by", default="", help="comma-separated config keys that split methods further, "
                                                  "e.g. reset_interval (the appendix's reset-interval table)")
    p.add_argument("--include-incomplete", action="store_true",
                   help="also use runs that have no evaluation at total_timesteps (interrupted or running)")
    p.add_argument("--figures", action=argparse.BooleanOptionalAction, default=True,
                   help="write PNG figures (needs matplotlib: pip install -r requirements-report.txt)")
    p.add_argument("--dpi", type=int, default=150, help="resolution of the PNG figures")
    p.add_argument("--tensorboard", metavar="DIR", default=None,
                   help="also write every run's CSV columns as TensorBoard scalars, one folder per run under DIR "
                        "(pip install tensorboard; the scripts themselves write CSVs only)")
    args = p.parse_args(argv)
    for name in ["last_evals", "reps", "bins", "dpi"]:
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.window is not None and args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        p.error(f"--out {args.out} is a file, not a folder: name a folder for the report")
    args.label_by = [k for k in args.label_by.split(",") if k]
    return args


# ---------------------------------------------------------------------------------------------
# Run folders: what the scripts write, read back into one dict per run.
# ---------------------------------------------------------------------------------------------
def find_run_dirs(paths):
    """Every folder holding a config.json, given itself or found under a given folder."""
    found = []

    def unreadable(e):
        raise ReportError(f"cannot read folder {e.filename}: {e.strerror}")

    for path in paths:
        if not os.path.exists(path):
            raise ReportError(f"no such folder: {path}")
        if not os.path.isdir(path):
            raise ReportError(f"not a folder: {path}")
        if not os.access(path, os.R_OK | os.X_OK):
            raise ReportError(f"cannot read folder {path}: permission denied")
        for root, dirs, files in os.walk(path, onerror=unreadable):
            dirs.sort()
            if "config.json" in files:
                found.append(os.path.normpath(root))
                dirs[:] = []  # a run folder holds no runs
    if not found:
        raise ReportError(f"no run folders (folders with a config.json) under {', '.join(paths)}")
    return sorted(set(found))


def read_columns(path, required=(), optional=False):
    """CSV -> {column: float array} (empty cells are NaN); a missing optional file is an empty table."""
    if optional and not os.path.exists(path):
        return {}
    try:
        with open(path, newline="") as f:
            text = f.read()
        if text and not text.endswith("\n"):  # the scripts end every row they write with one
            raise ValueError("its last row is cut (written in part when the run stopped)")
        rows = list(csv.reader(text.splitlines()))
        header, body = (rows[0], rows[1:]) if rows else ([], [])
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(f"no column {', '.join(missing)}")
        columns = {name: [] for name in header}
        for line, row in enumerate(body, start=2):
            try:
                for i, name in enumerate(header):
                    columns[name].append(float(row[i]) if i < len(row) and row[i] != "" else np.nan)
            except ValueError:
                raise ValueError(f"line {line} is not a row of numbers ({','.join(row)[:40]!r})") from None
        return {name: np.array(values) for name, values in columns.items()}
    except (OSError, ValueError, csv.Error) as e:
        raise LeftOut(f"cannot read {path}: {e}") from None


def load_run(run_dir, label_by=()):
    """One run folder read back; LeftOut where one of its files cannot be read."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise LeftOut(f"cannot read {path}: {e}") from None
    for key in ["env", "num_members", "reset_interval", "replay_ratio", "total_timesteps"]:
        if not isinstance(config, dict) or config.get(key) is None:
            raise LeftOut(f"{path} has no '{key}' (not a run of rde_sac.py, rde_dqn.py or rde_wcsac.py)")
    evals = read_columns(os.path.join(run_dir, "evals.csv"), ["global_step", "return_mean"])
    order = np.argsort(evals["global_step"], kind="stable")
    evals = {k: v[order] for k, v in evals.items()}
    resets = read_columns(os.path.join(run_dir, "resets.csv"), ["global_step", "member"], optional=True)
    progress = read_columns(os.path.join(run_dir, "progress.csv"), ["global_step"], optional=True)
    try:
        return {"dir": run_dir, "config": config, "algo": base_algorithm(config), "family": method_family(config),
                "method": method_label(config, label_by), "task": str(config["env"]),
                "env_id": str(config.get("env_id") or config["env"]), "rr": float(config["replay_ratio"]),
                "seed": config.get("seed"), "total": int(config["total_timesteps"]), "evals": evals,
                "progress": progress, "resets": resets.get("global_step", np.array([])),
                "reset_members": resets.get("member", np.array([])), "safe": "cost_mean" in evals,
                "complete": is_complete(evals, config["total_timesteps"])}
    except (TypeError, ValueError) as e:  # a setting that is not a number
        raise LeftOut(f"{path}: {e}") from None


def is_complete(evals, total_timesteps):
    """A run is complete when evals.csv has a row at global_step == total_timesteps: every script
    evaluates at its last step, so an interrupted run never has that row (sweep.py uses the same rule)."""
    return bool(np.any(evals.get("global_step", np.array([])) == int(total_timesteps)))


# ---------------------------------------------------------------------------------------------
# Methods (Sec. 4.1): recognised from config.json alone, never from folder names or the 'method' key.
# ---------------------------------------------------------------------------------------------
def base_algorithm(config):
    """X of the paper, from the keys each script writes: rde_wcsac.py has cost_limit and kappa,
    rde_dqn.py has reset_depth and start_e (epsilon-greedy), rde_sac.py has neither."""
    if "cost_limit" in config or "kappa" in config:
        return "WCSAC"
    if "reset_depth" in config or "start_e" in config:
        return "DQN"
    return "SAC"


def method_family(config):
    """One member without resets = X, one member with resets = SR+X, more members = RDE+X."""
    if int(config["num_members"]) > 1:
        return "RDE"
    return "SR" if int(config["reset_interval"]) > 0 else "X"


def method_label(config, label_by=()):
    """The method's name as the paper writes it (DQN, SR+DQN, RDE+DQN); RDE settings that differ from
    the paper's (N = 2, beta = 50, resets on) and the --label-by keys are appended, so that unlike runs
    are never averaged together."""
    algo, family = base_algorithm(config), method_family(config)
    name = algo if family == "X" else f"{family}+{algo}"
    extra = []
    if family == "RDE":
        if int(config["num_members"]) != 2:
            extra.append(f"N={config['num_members']}")
        if int(config["reset_interval"]) == 0:
            extra.append("no reset")
        if config.get("beta") is not None and float(config["beta"]) != 50:
            extra.append(f"beta={float(config['beta']):g}")
    extra += [f"{k}={config.get(k)}" for k in label_by]
    return f"{name} ({', '.join(extra)})" if extra else name


def method_order(label):
    family = 2 if label.startswith("RDE+") else 1 if label.startswith("SR+") else 0
    return family, "(" in label, label


# ---------------------------------------------------------------------------------------------
# Statistics: IQM and stratified bootstrap (Agarwal et al., NeurIPS 2021), numpy only.
# ---------------------------------------------------------------------------------------------
def iqm(scores, axis=-1):
    """Interquartile mean: the mean after dropping floor(n/4) scores at each end of the sorted n
    (scipy.stats.trim_mean(x, 0.25), which rliable's aggregate_iqm is)."""
    x = np.sort(np.asarray(scores, dtype=float), axis=axis)
    n = x.shape[axis]
    k = int(0.25 * n)
    return np.take(x, np.arange(k, n - k), axis=axis).mean(axis=axis)


def stratified_bootstrap_ci(per_task, stat=iqm, reps=2000, confidence=0.95, seed=0):
    """Point estimate and percentile interval of `stat` over the pooled scores of all tasks, each
    bootstrap sample drawing the runs of every task with replacement from that task alone
    (stratified by task, as rliable's StratifiedBootstrap). per_task: one 1-D array of run scores per task."""
    per_task = [np.asarray(t, dtype=float) for t in per_task if len(t)]
    if not per_task:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    samples = np.concatenate([t[rng.integers(0, len(t), size=(reps, len(t)))] for t in per_task], axis=1)
    boot = stat(samples, axis=1)
    lo, hi = np.percentile(boot, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(stat(np.concatenate(per_task))), float(lo), float(hi)


def bootstrap_band(values, reps=1000, confidence=0.95, seed=0):
    """Mean over seeds (rows) at each step (column) and its percentile bootstrap band; NaN = no value."""
    values = np.asarray(values, dtype=float)
    with np.errstate(all="ignore"), quiet():
        mean = np.nanmean(values, axis=0)
        if len(values) < 2:
            return mean, mean, mean
        idx = np.random.default_rng(seed).integers(0, len(values), size=(reps, len(values)))
        boot = np.nanmean(values[idx], axis=1)
        lo, hi = np.nanpercentile(boot, [50 * (1 - confidence), 50 * (1 + confidence)], axis=0)
    return mean, lo, hi


@contextlib.contextmanager
def quiet():
    """Silences numpy's 'mean of empty slice' warnings where NaN is the intended answer."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


# ---------------------------------------------------------------------------------------------
# Normalisation and collapse: returns mapped to [0, 1] between a random policy's score and the best
# evaluation seen for the task, so that negative returns (Pendulum, Pong) work like positive ones.
# ---------------------------------------------------------------------------------------------
# Random-policy returns of the 26 Atari-100k games (Mnih et al. 2015; the table rliable and DQN Zoo use).
ATARI_RANDOM = {
    "alien": 227.8, "amidar": 5.8, "assault": 222.4, "asterix": 210.0, "bankheist": 14.2, "battlezone": 2360.0,
    "boxing": 0.1, "breakout": 1.7, "choppercommand": 811.0, "crazyclimber": 10780.5, "demonattack": 152.1,
    "freeway": 0.0, "frostbite": 65.2, "gopher": 257.6, "hero": 1027.0, "jamesbond": 29.0, "kangaroo": 52.0,
    "krull": 1598.0, "kungfumaster": 258.5, "mspacman": 307.3, "pong": -20.7, "privateeye": 24.9,
    "qbert": 163.9, "roadrunner": 11.5, "seaquest": 68.4, "upndown": 533.4}


def atari_key(name):
    """'Pong', 'ALE/Pong-v5', 'PongNoFrameskip-v4', 'Ms Pacman' -> 'pong' / 'mspacman'."""
    name = re.sub(r"^ALE/", "", str(name), flags=re.I)
    name = re.sub(r"(NoFrameskip)?-v\d+$", "", name, flags=re.I)
    return re.sub(r"[^a-z0-9]", "", name.lower())


def read_random_scores(path):
    """--random-scores: a CSV with a header row 'task,score'."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not {"task", "score"} <= set(reader.fieldnames or []):
                raise ValueError(f"columns are {reader.fieldnames}")
            return {row["task"]: float(row["score"]) for row in reader}
    except (OSError, csv.Error, TypeError, ValueError) as e:
        raise ReportError(f"cannot read {path}: need columns task,score with numeric scores ({e})") from None


def random_score(task, runs, table=None):
    """A random policy's return on `task`, and where it came from, first found of:
    1. the --random-scores table (by the task's name or environment id);
    2. the standard random scores of the Atari-100k games;
    3. the mean return of the training episodes that ended within the initial collection steps
       (global_step <= learning_starts, from progress.csv), in which all three scripts act uniformly at random;
    4. the lowest evaluation return seen for the task (then 0 is the worst seen, not random)."""
    table = table or {}
    ids = {task} | {str(r["config"].get("env_id")) for r in runs}
    for name in ids:
        if name in table:
            return table[name], "--random-scores"
    if atari_key(task) in ATARI_RANDOM and any(r["algo"] == "DQN" for r in runs):
        return ATARI_RANDOM[atari_key(task)], "Atari random-policy table"
    early = []
    for r in runs:
        p, starts = r["progress"], r["config"].get("learning_starts")
        if starts is not None and "episodic_return" in p:
            keep = (p["global_step"] <= float(starts)) & np.isfinite(p["episodic_return"])
            early.extend(p["episodic_return"][keep])
    if early:
        return float(np.mean(early)), f"initial random steps ({len(early)} episodes)"
    lowest = [np.nanmin(r["evals"]["return_mean"]) for r in runs if len(r["evals"]["return_mean"])]
    return (float(min(lowest)), "lowest evaluation seen") if lowest else (math.nan, "none")


def normalise01(x, low, high):
    """(x - low) / (high - low) clipped to [0, 1]; NaN when high <= low (nothing to scale by)."""
    if not high > low:
        return np.full(np.shape(x), np.nan)
    return np.clip((np.asarray(x, dtype=float) - low) / (high - low), 0.0, 1.0)


def retention_per_reset(steps, returns, reset_steps, low, high, window=None):
    """For each reset: the lowest normalised evaluation return in its window divided by the last
    normalised return before it. An evaluation at the step of a reset measures the agent before that reset
    (every script evaluates before the resets of its step), so it is the last one "before"; the window runs
    from after the reset up to and including the step of the next reset (or `window` env steps). Retention
    is NaN where there is no evaluation before or in the window, or where the return before was at the
    random level (nothing to lose)."""
    steps, returns = np.asarray(steps, dtype=float), np.asarray(returns, dtype=float)
    reset_steps = np.asarray(reset_steps, dtype=float)
    rows = []
    for j, s in enumerate(reset_steps):
        stop = reset_steps[j + 1] if j + 1 < len(reset_steps) else math.inf
        after = (steps > s) & (steps <= stop) & (steps <= s + (window if window else math.inf))
        before = steps <= s
        row = {"reset_step": int(s), "before_step": None, "before": math.nan, "after_step": None,
               "after_min": math.nan, "before_norm": math.nan, "after_norm": math.nan, "retention": math.nan}
        if before.any():
            i = np.flatnonzero(before)[-1]
            row.update(before_step=int(steps[i]), before=returns[i],
                       before_norm=float(normalise01(returns[i], low, high)))
        if after.any():
            i = np.flatnonzero(after)[np.argmin(returns[after])]
            row.update(after_step=int(steps[i]), after_min=returns[i],
                       after_norm=float(normalise01(returns[i], low, high)))
        if row["before_norm"] > 0 and not math.isnan(row["after_norm"]):
            row["retention"] = row["after_norm"] / row["before_norm"]
        rows.append(row)
    return rows


def run_score(run, args):
    steps, returns = run["evals"]["global_step"], run["evals"]["return_mean"]
    if not len(returns):
        return math.nan
    if args.score == "auc" and len(returns) > 1:
        return float(np.sum((returns[1:] + returns[:-1]) / 2 * np.diff(steps)) / (steps[-1] - steps[0]))
    return float(np.mean(returns[-1:] if args.score == "auc" else returns[-args.last_evals:]))


def base_normalisers(algo, tasks, scores, randoms, mode):
    """Per task, the map of a score to Fig. 2's normalised score, and a note where the task departs.
    'base': score / mean of X at RR 1 (the paper); where that mean is <= 0 (negative returns) the ratio
    means nothing, so that task falls back to 'base-random': (score - random) / (X at RR 1 - random)."""
    if mode == "raw":
        return {t: (lambda x: x) for t in tasks}, []
    maps, notes = {}, []
    for task in tasks:
        base = scores.get((task, algo, 1.0))
        if not base:
            notes.append(f"{task}: no {algo} run at RR 1 to normalise by; left out of the IQM")
            continue
        b, r = float(np.mean(base)), randoms[task][0]
        if mode == "base" and b > 0:
            maps[task] = lambda x, b=b: x / b
        elif b - r > 0:
            maps[task] = lambda x, b=b, r=r: (x - r) / (b - r)
            if mode == "base":
                notes.append(f"{task}: {algo} at RR 1 scores {b:.4g} <= 0, so (score - random) / ({algo} - random) "
                             f"with random = {r:.4g}")
        else:
            notes.append(f"{task}: {algo} at RR 1 ({b:.4g}) is not above random ({r:.4g}); left out of the IQM")
    return maps, notes


# ---------------------------------------------------------------------------------------------
# The paper's numbers: Tables 10 (Atari-100k) and 11 (MiniGrid) as printed, in paper/scores.csv, beside the
# runs that cover their cells. Fig. 2a and 3 (DMC) have no table in the paper, so DMC runs have nothing to meet.
# ---------------------------------------------------------------------------------------------
PAPER_SCORES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "paper", "scores.csv")
PAPER_TABLES = {"10": "Atari-100k", "11": "MiniGrid"}
# The env steps of the paper's protocol: Atari-100k's 100k (App. B.2); MiniGrid's the paper does not print, its
# curves' x-axes are in units of 1e6 steps, and rde_dqn.py's MiniGrid default is 1e6.
PROTOCOL_STEPS = {"10": 100_000, "11": 1_000_000}


def read_paper_scores():
    """paper/scores.csv beside report.py as a list of rows (replay_ratio and score also as floats); none where
    the file is absent (report.py copied alone)."""
    if not os.path.exists(PAPER_SCORES):
        return []
    with open(PAPER_SCORES, newline="") as f:
        return [{**row, "rr": float(row["replay_ratio"]), "value": float(row["score"])} for row in csv.DictReader(f)]


def final_step(run):
    return int(run["evals"]["global_step"][-1])


def protocol_scores(runs, steps):
    """The final evaluations of the runs whose final evaluation is at the protocol's `steps` (the paper's tables
    report a score at the end of training), and how many runs ended shorter or longer."""
    final = [float(r["evals"]["return_mean"][-1]) for r in runs if final_step(r) == steps]
    return final, sum(final_step(r) < steps for r in runs), sum(final_step(r) > steps for r in runs)


def paper_verdict(paper_value, lo, hi, runs):
    if runs < 2:
        return "one run: no interval, not compared"
    return "inside" if lo <= paper_value <= hi else "outside"


def paper_cell_row(cell, runs, args):
    """One per-task cell: the runs' final evaluation, mean over seeds and its 95% bootstrap interval, beside
    the paper's number; runs of another length than the protocol are labelled and never compared."""
    steps = PROTOCOL_STEPS[cell["table"]]
    final, shorter, longer = protocol_scores(runs, steps)
    row = {"table": cell["table"], "task": cell["task"], "method": cell["method"], "rr": cell["rr"],
           "runs": len(runs), "mean": math.nan, "lo": math.nan, "hi": math.nan, "paper": cell["score"]}
    if final:
        row["mean"], row["lo"], row["hi"] = stratified_bootstrap_ci([final], stat=np.mean, reps=args.reps,
                                                                    seed=args.seed)
        row["verdict"] = paper_verdict(cell["value"], row["lo"], row["hi"], len(final))
    else:
        row["verdict"] = f"{'shorter' if shorter else 'longer'} than the paper's protocol ({steps} env steps): " \
                         "not compared"
    if final and shorter + longer:
        row["verdict"] += f"; {shorter + longer} run(s) of another length than {steps} env steps left out"
    return row


def paper_aggregate_rows(paper, runs, args):
    """Table 10's IQM and Mean rows, of the runs' final evaluations normalised as the paper normalises,
    pooled over the runs of all games; compared only where the runs cover all 26 games."""
    games = sorted({p["env_id"] for p in paper if p["table"] == "10" and p["env_id"]})
    final = {key: protocol_scores(rs, PROTOCOL_STEPS["10"])[0]
             for key, rs in group(runs, "env_id", "method", "rr").items()}
    rows = []
    for cell in [p for p in paper if p["table"] == "10" and p["task"] in ("IQM", "Mean")]:
        per_task = normalised_by_dqn_at_rr1(final, games, cell["method"], cell["rr"])
        if not per_task:
            continue
        point, lo, hi = stratified_bootstrap_ci(per_task, stat=iqm if cell["task"] == "IQM" else np.mean,
                                                reps=args.reps, seed=args.seed)
        runs_used = sum(len(t) for t in per_task)
        if len(per_task) == len(games):
            verdict = paper_verdict(cell["value"], lo, hi, runs_used)
        else:
            verdict = f"{len(per_task)} of {len(games)} games: not compared"
        rows.append({"table": "10", "task": cell["task"], "method": cell["method"], "rr": cell["rr"],
                     "runs": runs_used, "mean": point, "lo": lo, "hi": hi, "paper": cell["score"], "verdict": verdict})
    return rows


def normalised_by_dqn_at_rr1(final, games, method, rr):
    """Per game, the final evaluations of `method` at `rr` divided by the mean final evaluation of DQN at RR 1
    on that game: Table 10's normalisation, a plain ratio even where that mean is negative (Pong), as the
    paper's IQM and Mean rows are (docs/report.md). Games without both, or with a mean of 0, are left out."""
    per_task = []
    for game in games:
        scores, base = final.get((game, method, rr)), final.get((game, "DQN", 1.0))
        if scores and base and np.mean(base) != 0:
            per_task.append(np.array(scores) / np.mean(base))
    return per_task


def paper_comparison(runs, paper, args):
    """The rows of the paper's tables that these runs cover: every per-task cell with a run of the same task,
    method and replay ratio, then Table 10's IQM and Mean rows."""
    by_cell = group(runs, "env_id", "method", "rr")
    rows = [paper_cell_row(p, by_cell[p["env_id"], p["method"], p["rr"]], args) for p in paper
            if (p["env_id"], p["method"], p["rr"]) in by_cell]
    return rows + paper_aggregate_rows(paper, runs, args)


def paper_text(rows, args):
    tables = " and ".join(f"Table {t} ({PAPER_TABLES[t]})" for t in sorted({r["table"] for r in rows}))
    return (f"### Beside the paper's {tables}\n\nEach run's final evaluation (at the end of the paper's protocol: "
            f"{PROTOCOL_STEPS['10']} env steps on Atari-100k, {PROTOCOL_STEPS['11']} on MiniGrid), mean over runs "
            f"and 95% bootstrap interval ({args.reps} resamples), beside the paper's number as it prints it; inside: "
            "the paper's number lies in the interval. IQM and Mean: of the final evaluations divided per game by "
            "the runs' own DQN at RR 1, as the paper normalises, over all runs of all games.\n\n"
            + md_table(["Table", "Task", "Method", "RR", "runs", "mean [95% interval]", "paper", "paper vs. interval"],
                       [paper_row_cells(r) for r in rows]))


def paper_row_cells(row):
    digits = 3 if row["task"] in ("IQM", "Mean") else None
    interval = f"{fmt(row['mean'], digits)} [{fmt(row['lo'], digits)}, {fmt(row['hi'], digits)}]" \
        if math.isfinite(row["mean"]) else "–"
    verdict = "**outside**" if row["verdict"] == "outside" else row["verdict"]
    return [row["table"], row["task"], row["method"], rr_text(row["rr"]), row["runs"], interval, row["paper"], verdict]


# ---------------------------------------------------------------------------------------------
# Tables (Markdown and CSV)
# ---------------------------------------------------------------------------------------------
def fmt(x, digits=None):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if digits is not None:
        return f"{x:.{digits}f}"
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}" if abs(x) >= 1 else f"{x:.3g}"


def md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_csv(path, rows, fields):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows({k: f"{v:.7g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)


def slug(text):
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", text).strip("_")


def rr_text(rr):
    return f"{rr:g}"


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
COLOURS = {"X": "tab:blue", "SR": "tab:orange", "RDE": "tab:red"}
OTHER_COLOURS = ["tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]


def colour_of(label, labels):
    plain = {"X": label.count("+") == 0 and "(" not in label, "SR": label.startswith("SR+") and "(" not in label,
             "RDE": label.startswith("RDE+") and "(" not in label}
    for family, yes in plain.items():
        if yes:
            return COLOURS[family]
    others = [m for m in labels if "(" in m]
    return OTHER_COLOURS[others.index(label) % len(OTHER_COLOURS)] if label in others else "black"


def import_pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ReportError("figures need matplotlib: pip install -r requirements-report.txt "
                          "(or --no-figures for the tables alone)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def eval_matrix(runs, column):
    """Runs x union of their evaluation steps (NaN where a run has no evaluation at a step)."""
    steps = np.unique(np.concatenate([r["evals"]["global_step"] for r in runs]))
    values = np.full((len(runs), len(steps)), np.nan)
    for i, r in enumerate(runs):
        values[i, np.searchsorted(steps, r["evals"]["global_step"])] = r["evals"][column]
    return steps, values


def progress_matrix(runs, column, points=200, cumulative=True):
    """Runs x a common grid of env steps, each run's progress.csv column interpolated onto it (a cumulative
    one from 0 at step 0; another from its first row on, NaN before it)."""
    grid = np.linspace(0, max(r["total"] for r in runs), points + 1)[1:]
    values = np.full((len(runs), len(grid)), np.nan)
    for i, r in enumerate(runs):
        p = r["progress"]
        ok = np.isfinite(p.get(column, np.array([])))
        if ok.any():
            steps, column_values = p["global_step"][ok], p[column][ok]
            if cumulative:
                steps, column_values = np.r_[0.0, steps], np.r_[0.0, column_values]
            values[i] = np.interp(grid, steps, column_values, left=np.nan)
            values[i, grid > r["total"]] = np.nan
    return grid, values


def plot_curves(plt, path, task, rr, by_method, args):
    """Fig. 3 (and Fig. 6 for safe runs): mean over seeds, 95% bootstrap band, dashed lines at resets."""
    safe = any(r["safe"] for runs in by_method.values() for r in runs)
    panels = [("evals", "return_mean", "evaluation return")]
    if safe:
        panels += [("evals", "cost_mean", "evaluation cost"),
                   ("progress", "cumulative_cost", "cumulative training cost")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.4), squeeze=False)
    labels = list(by_method)
    for ax, (source, column, title) in zip(axes[0], panels):
        for label, runs in by_method.items():
            runs = [r for r in runs if source == "progress" or column in r["evals"]]
            if not runs:
                continue
            steps, values = eval_matrix(runs, column) if source == "evals" else progress_matrix(runs, column)
            mean, lo, hi = bootstrap_band(values, reps=min(args.reps, 1000), seed=args.seed)
            c = colour_of(label, labels)
            ax.plot(steps, mean, color=c, lw=1.4, label=f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})")
            if len(runs) > 1:
                ax.fill_between(steps, lo, hi, color=c, alpha=0.2, lw=0)
            for s in np.unique(np.concatenate([r["resets"] for r in runs])):
                ax.axvline(s, color=c, ls=(0, (3, 2)), lw=1.0, alpha=0.75)
        if column == "cost_mean":  # the constraint: the cost limit of one episode
            limits = sorted({float(r["config"]["cost_limit"]) for runs in by_method.values() for r in runs})
            for limit in limits:
                ax.axhline(limit, color="black", lw=1.0, ls="--", label=f"cost limit {limit:g} per episode")
        if column == "cumulative_cost":  # what the limit allows: cost_limit per episode of episode_length steps
            xmax = max(r["total"] for runs in by_method.values() for r in runs)
            pairs = {(float(r["config"]["cost_limit"]), int(r["config"].get("episode_length") or 1000))
                     for runs in by_method.values() for r in runs}
            for limit, length in sorted(pairs):
                ax.plot([0, xmax], [0, limit * xmax / length], color="black", lw=1.0, ls="--",
                        label=f"limit {limit:g} per {length}-step episode")
        if column in ("cost_mean", "cumulative_cost"):
            ax.legend(fontsize=7, loc="upper left")
        ax.set_xlabel("environment steps")
        ax.set_ylabel(title)
        ax.set_title(f"{task} (RR {rr_text(rr)}): {title}", fontsize=9)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=args.dpi)
    plt.close(fig)


def plot_critic(plt, path, task, rr, by_method, args):
    """Safe runs: what steers the multiplier. Above, one panel per method: the discounted cost met from the
    evaluation episodes' first states against the safety critic's Q_c and CVaR there (evals.csv). Below, all methods
    together: the critic's CVaR on the training minibatches against the per-step budget d, which the multiplier
    compares (progress.csv 'cvar'), and lambda, the mean over members (progress.csv lambda_k), with their legend
    beside them. Means over seeds; dashed lines at resets."""
    labels = list(by_method)
    cols = min(3, len(labels))
    rows = -(-len(labels) // cols)
    fig = plt.figure(figsize=(4.6 * cols + 2.4, 2.6 * rows + 3.0), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[2.6 * rows, 3.0])
    cost = top.subplots(rows, cols, squeeze=False, sharex=True, sharey=True).ravel()
    cvar, lam = bottom.subplots(1, 2)
    with quiet():  # a step no seed has logged yet is NaN: no line there
        for ax, (label, runs) in zip(cost, by_method.items()):
            critic_lines([ax, cvar, lam], label, runs, colour_of(label, labels))
            ax.set_title(label, fontsize=8)
    for ax in cost[len(labels):]:
        ax.remove()
    for budget in sorted({float(r["config"]["cost_budget"]) for rs in by_method.values() for r in rs
                          if r["config"].get("cost_budget") is not None}):
        cvar.axhline(budget, color="black", lw=1.0, ls="--", label=f"d = {budget:.3g}")
    top.suptitle(f"{task} (RR {rr_text(rr)}): cost-to-go from the first state, met and as the critic sees it",
                 fontsize=9)
    cvar.set_title("the critic's CVaR on the minibatches vs the budget d", fontsize=9)
    lam.set_title("lambda (mean over members)", fontsize=9)
    for ax, ylabel in [*((ax, "discounted cost") for ax in cost[:len(labels)]), (cvar, "discounted cost"),
                       (lam, "lambda")]:
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    if cost[0].lines:  # the same three line styles in every method's panel: one legend says which is which
        cost[0].legend(cost[0].lines[:3], ["met", "critic CVaR", "critic Q_c"], fontsize=7)
    handles, names = cvar.get_legend_handles_labels()
    bottom.legend(handles, names, loc="outside right upper", fontsize=7)
    fig.savefig(path, dpi=args.dpi)
    plt.close(fig)


def lambda_mean(progress):
    """The members' mean lambda per progress row (progress.csv lambda_k), or None where the run logs none."""
    lambdas = [v for k, v in progress.items() if re.fullmatch(r"lambda_\d+", k)]
    return np.mean(lambdas, axis=0) if lambdas else None


def critic_lines(axes, label, runs, c):
    """One method's lines of plot_critic's three panels, means over its seeds."""
    with_critic = [r for r in runs if "critic_cvar" in r["evals"]]
    for column, ls, name in [("discounted_cost", "-", "met"), ("critic_cvar", "--", "critic CVaR"),
                             ("critic_qc", ":", "critic Q_c")] if with_critic else []:
        steps, values = eval_matrix(with_critic, column)
        axes[0].plot(steps, np.nanmean(values, axis=0), color=c, ls=ls, lw=1.3, label=f"{label}: {name}")
    def with_lambda_mean(r):  # a copy: the run's own progress columns stay as read
        lam = lambda_mean(r["progress"])
        return {**r, "progress": {**r["progress"], **({"lambda_mean": lam} if lam is not None else {})}}
    for ax, column, rs in [(axes[1], "cvar", runs), (axes[2], "lambda_mean", [with_lambda_mean(r) for r in runs])]:
        grid, values = progress_matrix(rs, column, cumulative=False)
        ax.plot(grid, np.nanmean(values, axis=0), color=c, lw=1.3, label=label)
        for s in np.unique(np.concatenate([r["resets"] for r in runs])):
            ax.axvline(s, color=c, ls=(0, (3, 2)), lw=1.0, alpha=0.75)


def binned_p_select(progress, num_members, total, bins):
    """Fraction of policy steps in which member k's proposal was taken, per time bin (Fig. 4b): each
    progress row covers the steps since the row before, so rows are weighted by their step counts."""
    columns = [f"p_select_{k}" for k in range(num_members)]
    edges = np.linspace(0, total, bins + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    if any(c not in progress for c in columns) or not len(progress["global_step"]):
        return centres, np.full((bins, num_members), np.nan)
    steps = progress["global_step"]
    weight = np.diff(np.concatenate([[0.0], steps]))
    probs = np.stack([progress[c] for c in columns], axis=1)
    ok = np.isfinite(probs).all(axis=1)
    b = np.clip(np.searchsorted(edges, steps[ok], side="left") - 1, 0, bins - 1)
    mass = np.bincount(b, weights=weight[ok], minlength=bins)
    out = np.stack([np.bincount(b, weights=weight[ok] * probs[ok, k], minlength=bins) for k in range(num_members)], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return centres, np.where(mass[:, None] > 0, out / mass[:, None], np.nan)


def plot_p_select(plt, path, task, rr, label, runs, args):
    n = int(runs[0]["config"]["num_members"])
    total = max(r["total"] for r in runs)
    rows = min(int(np.isfinite(r["progress"].get("p_select_0", np.array([]))).sum()) for r in runs)
    bins = max(1, min(args.bins, rows))  # no bin finer than the rows: short runs log few episodes
    per_run = [binned_p_select(r["progress"], n, total, bins)[1] for r in runs]
    centres = binned_p_select({}, n, total, bins)[0]
    with np.errstate(all="ignore"), quiet():
        mean = np.nanmean(np.stack(per_run), axis=0)
    fig, ax = plt.subplots(figsize=(4.6, 3.0))
    for k in range(n):
        line, = ax.plot(centres, mean[:, k], lw=1.3, marker="." if bins < 40 else None,
                        label=f"member {k} (theta_{k + 1})")
        for s in np.unique(np.concatenate([r["resets"][r["reset_members"] == k] for r in runs])):
            ax.axvline(s, color=line.get_color(), ls=(0, (3, 2)), lw=1.0, alpha=0.75)
    ax.axhline(1 / n, color="gray", lw=0.6, ls="--")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("empirical p_select")
    ax.set_title(f"{label} on {task} (RR {rr_text(rr)}), {len(runs)} seed{'s' * (len(runs) > 1)}", fontsize=9)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=args.dpi)
    plt.close(fig)


def plot_iqm(plt, path, algo, rows, ylabel, args):
    """Fig. 2: IQM against the replay ratio, one line per method, 95% stratified-bootstrap intervals."""
    rrs = sorted({r["rr"] for r in rows})
    labels = sorted({r["method"] for r in rows}, key=method_order)
    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    for label in labels:
        pts = sorted((rrs.index(r["rr"]), r["iqm"], r["lo"], r["hi"]) for r in rows if r["method"] == label)
        x, y, lo, hi = map(np.array, zip(*pts))
        ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", capsize=3, lw=1.4, color=colour_of(label, labels),
                    label=label)
    ax.set_xticks(range(len(rrs)), [rr_text(r) for r in rrs])
    ax.set_xlabel("replay ratio")
    ax.set_ylabel(ylabel, fontsize=8)
    ax.set_title(f"IQM, {algo} tasks", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=args.dpi)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# The report: the runs read, then one section after another, each written to its own file and to report.md
# ---------------------------------------------------------------------------------------------
# config.json's keys that say where a run logged and how it showed, not what it ran
NOT_SETTINGS = {"log_dir", "argv", "resume", "overwrite", "progress_bar", "tensorboard", "threads", "cuda", "device"}


def load_runs(args):
    """The runs to report; every run folder left out is named on stderr with the reason, one line each."""
    runs, kept = [], []
    for d in find_run_dirs(args.paths):
        try:
            runs.append(load_run(d, args.label_by))
        except LeftOut as e:
            print(f"report.py: left out {d}: {e}", file=sys.stderr)
    for r in runs:
        if not len(r["evals"]["global_step"]):
            why = "no evaluation yet (evals.csv has no rows)"
        elif not r["complete"] and not args.include_incomplete:
            why = "incomplete, no evaluation at total_timesteps (--include-incomplete uses it)"
        else:
            kept.append(r)
            continue
        print(f"report.py: left out {r['dir']}: {why}", file=sys.stderr)
    if not kept:
        raise ReportError("no run to report: every run folder was left out (the lines above say why)")
    same = {}
    for r in kept:  # a copied run folder would count as one more seed
        same.setdefault(json.dumps({k: v for k, v in r["config"].items() if k not in NOT_SETTINGS}, sort_keys=True,
                                   default=str), []).append(r["dir"])
    for dirs in (d for d in same.values() if len(d) > 1):
        print(f"report.py: {len(dirs)} runs of the same settings and seed (copies?), each counted as a run: "
              f"{', '.join(dirs)}", file=sys.stderr)
    return kept


def group(runs, *keys):
    out = {}
    for r in runs:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def write_text(path, text):
    with open(path, "w") as f:
        f.write(text)


# The names of the files report.py writes (the table of docs/report.md)
REPORT_FILES = re.compile(r"(report|iqm|collapse|collapse_runs|normalisation)\.md|(runs|scores|iqm|paper|safety_runs|"
                          r"collapse_resets)\.csv|(scores|cost|safety)_(SAC|DQN|WCSAC)\.md|iqm_(SAC|DQN|WCSAC)\.png|"
                          r"(curves|critic)_.+_rr[^_]+\.png|p_select_.+_rr[^_]+_.+\.png")


def remove_older_report(out):
    """Where `out` holds a report of report.py's (its report.md says so), the files of it, told by their names, go
    before a new one is written, so that none is left from runs or tasks no longer reported; no other file."""
    try:
        with open(os.path.join(out, "report.md")) as f:
            ours = f.readline() == "# RDE report\n"
    except (OSError, UnicodeDecodeError):
        return
    for name in sorted(os.listdir(out)) if ours else []:
        if REPORT_FILES.fullmatch(name) and os.path.isfile(os.path.join(out, name)):
            os.remove(os.path.join(out, name))


def report(args):
    runs = load_runs(args)
    plt = import_pyplot() if args.figures else None
    if args.tensorboard:
        write_tensorboard(runs, args.tensorboard)
    table = read_random_scores(args.random_scores) if args.random_scores else None
    os.makedirs(args.out, exist_ok=True)  # from here on an OSError is one of writing (main)
    remove_older_report(args.out)
    randoms = {t: random_score(t, rs, table) for (t,), rs in group(runs, "task").items()}
    write_runs_csv(runs, args)
    page = ["# RDE report\n", f"{len(runs)} runs from {', '.join(args.paths)}: {len(randoms)} task(s), methods "
            f"{', '.join(sorted({r['method'] for r in runs}, key=method_order))}.\n"]
    page += score_sections(runs, randoms, plt, args)
    page.append(collapse_section(runs, randoms, args))
    if plt:
        page += figure_sections(runs, plt, args)
    write_text(os.path.join(args.out, "report.md"), "\n".join(page))
    return args.out


LOSS_COLUMNS = {"qf_value", "q_value", "cvar"}  # the update's statistics beside its *_loss columns (STATS)


def tensorboard_tag(log, column):
    """CleanRL's names: eval/<column> for evals.csv; losses/<column> for the update's; charts/<column> else."""
    if log == "evals":
        return f"eval/{column}"
    return f"losses/{column}" if column.endswith("_loss") or column in LOSS_COLUMNS else f"charts/{column}"


def write_tensorboard(runs, out):
    """Each run's progress.csv and evals.csv as scalars at their global_step, in out/<run folder> (below the folders
    the runs share); an event file of an earlier export there is replaced, so an export can be run again."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ReportError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    dirs = [os.path.abspath(r["dir"]) for r in runs]
    common = os.path.commonpath(dirs) if len(dirs) > 1 else os.path.dirname(dirs[0])
    for run, run_dir in zip(runs, dirs):
        folder = os.path.join(out, os.path.relpath(run_dir, common))
        os.makedirs(folder, exist_ok=True)
        for name in os.listdir(folder):
            if name.startswith("events.out.tfevents."):
                os.remove(os.path.join(folder, name))
        writer = SummaryWriter(folder)
        for log, table in [("progress", run["progress"]), ("evals", run["evals"])]:
            steps = table.get("global_step", [])
            for column, values in table.items():
                for step, value in zip(steps, values) if column not in ("global_step", "grad_step") else []:
                    if np.isfinite(value):
                        writer.add_scalar(tensorboard_tag(log, column), float(value), int(step))
        writer.close()


def write_runs_csv(runs, args):
    fields = ["dir", "algo", "method", "task", "rr", "seed", "total", "complete"]
    write_csv(os.path.join(args.out, "runs.csv"),
              [{**{k: r[k] for k in fields}, "resets": len(r["resets"]), "score": run_score(r, args)}
               for r in runs], fields + ["resets", "score"])


# --- scores: the per-task tables laid out like the appendix's Atari and MiniGrid tables, IQM (Fig. 2), cost
IQM_LABELS = {"raw": "IQM of evaluation return", "base": "IQM of return / {X} at RR 1",
              "base-random": "IQM of (return - random) / ({X} at RR 1 - random)"}


def score_sections(runs, randoms, plt, args):
    """Per base algorithm X: the score table (beside the paper's tables where the runs cover their cells), the
    IQM table and figure, and the cost table of safe runs; scores.csv, iqm.csv, iqm.md and paper.csv for all."""
    scores = {key: [run_score(r, args) for r in rs]
              for key, rs in group(runs, "task", "method", "rr").items()}
    paper = read_paper_scores()
    page, score_rows, iqm_rows, iqm_texts, paper_rows = [], [], [], [], []
    for (algo,), algo_runs in sorted(group(runs, "algo").items()):
        tasks = sorted({r["task"] for r in algo_runs})
        # the paper's layout: a column group per replay ratio, in each the same methods ("–" where absent)
        methods = sorted({r["method"] for r in algo_runs}, key=method_order)
        cols = [(rr, m) for rr in sorted({r["rr"] for r in algo_runs}) for m in methods]
        header = ["Task"] + [f"{m} (RR {rr_text(rr)})" for rr, m in cols]
        maps, notes = base_normalisers(algo, tasks, scores, randoms, args.normalise)
        ylabel = IQM_LABELS[args.normalise].format(X=algo)
        rows, task_rows, normalised = per_task_rows(algo, tasks, cols, scores, maps)
        iqm_row, mean_row, algo_iqm = aggregate_rows(algo, cols, normalised, args)
        text = score_text(algo, header, rows + [iqm_row, mean_row], notes, ylabel, args)
        algo_paper = paper_comparison(algo_runs, paper, args) if args.score == "final" else []
        if algo_paper:
            text += "\n" + paper_text(algo_paper, args)
        write_text(os.path.join(args.out, f"scores_{algo}.md"), text)
        page.append(text)
        if algo_iqm:
            iqm_texts.append(iqm_text(algo, algo_iqm, ylabel, args))
            page.append(iqm_texts[-1])
            if plt:
                plot_iqm(plt, os.path.join(args.out, f"iqm_{algo}.png"), algo, algo_iqm, ylabel, args)
                page.append(f"![IQM {algo}](iqm_{algo}.png)\n")
        safe_runs = [r for r in algo_runs if "cumulative_cost" in r["progress"]]
        if safe_runs:
            page.append(cost_text(algo, safe_runs, header, tasks, cols))
            write_text(os.path.join(args.out, f"cost_{algo}.md"), page[-1])
            page.append(safety_text(algo, safe_runs, args))
            write_text(os.path.join(args.out, f"safety_{algo}.md"), page[-1])
        score_rows, iqm_rows, paper_rows = score_rows + task_rows, iqm_rows + algo_iqm, paper_rows + algo_paper
    write_csv(os.path.join(args.out, "scores.csv"), score_rows,
              ["algo", "task", "rr", "method", "runs", "mean", "std", "normalised_mean"])
    write_csv(os.path.join(args.out, "iqm.csv"), iqm_rows, ["algo", "method", "rr", "iqm", "lo", "hi", "runs", "tasks"])
    write_text(os.path.join(args.out, "iqm.md"), "\n".join(iqm_texts))
    if paper_rows:
        write_csv(os.path.join(args.out, "paper.csv"), paper_rows,
                  ["table", "task", "method", "rr", "runs", "mean", "lo", "hi", "paper", "verdict"])
    return page


def per_task_rows(algo, tasks, cols, scores, maps):
    """The rows of the per-task table (mean over seeds, the best of a row in bold), their scores.csv rows, and
    each column's normalised scores, one array per task, for the IQM and Mean rows."""
    rows, csv_rows, normalised = [], [], {}
    for task in tasks:
        cells = [scores.get((task, m, rr), []) for rr, m in cols]
        means = [float(np.mean(c)) if c else math.nan for c in cells]
        with quiet():
            top = np.nanmax(means)
        rows.append([task] + [("–" if not c else f"**{fmt(v)}**" if v == top and len(cols) > 1 else fmt(v))
                              for v, c in zip(means, cells)])
        for (rr, m), c, v in zip(cols, cells, means):
            if not c:
                continue
            x = maps[task](np.array(c, dtype=float)) if task in maps else None
            csv_rows.append({"algo": algo, "task": task, "rr": rr, "method": m, "runs": len(c), "mean": v,
                             "std": float(np.std(c)), "normalised_mean": math.nan if x is None else float(np.mean(x))})
            if x is not None:
                normalised.setdefault((rr, m), []).append(x)
    return rows, csv_rows, normalised


def aggregate_rows(algo, cols, normalised, args):
    """The IQM and Mean rows under the per-task table, and each column's IQM with its 95% stratified-bootstrap
    interval (Fig. 2)."""
    iqm_row, mean_row, iqm_rows = ["IQM"], ["Mean"], []
    for rr, m in cols:
        per_task = normalised.get((rr, m), [])
        point, lo, hi = stratified_bootstrap_ci(per_task, reps=args.reps, seed=args.seed)
        iqm_row.append(fmt(point, 3))
        mean_row.append(fmt(float(np.mean(np.concatenate(per_task))), 3) if per_task else "–")
        if per_task:
            iqm_rows.append({"algo": algo, "method": m, "rr": rr, "iqm": point, "lo": lo, "hi": hi,
                             "runs": sum(len(t) for t in per_task), "tasks": len(per_task)})
    return iqm_row, mean_row, iqm_rows


def score_text(algo, header, rows, notes, ylabel, args):
    score = "last evaluation" if args.last_evals == 1 else f"mean of its last {args.last_evals} evaluations"
    what = "final evaluation return"
    if args.score == "auc":
        score, what = "area under its evaluation curve over the steps it spans (its mean return)", "area under the curve"
    text = (f"## {algo}: {what} per task\n\nMean over seeds of each run's {score}; the best of each "
            f"row in bold. IQM and Mean rows: {ylabel.replace('IQM of ', '')}.\n\n" + md_table(header, rows))
    return text + "\n" + "\n".join(f"- {n}" for n in notes) + "\n" if notes else text


def iqm_text(algo, iqm_rows, ylabel, args):
    rrs = sorted({r["rr"] for r in iqm_rows})
    labels = sorted({r["method"] for r in iqm_rows}, key=method_order)
    cell = {(r["method"], r["rr"]): f"{r['iqm']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}] ({r['runs']}/{r['tasks']})"
            for r in iqm_rows}
    return (f"## {algo}: IQM over runs and tasks (Fig. 2)\n\n{ylabel}; 95% stratified-bootstrap interval "
            f"({args.reps} resamples); (runs/tasks).\n\n"
            + md_table(["Method"] + [f"RR {rr_text(rr)}" for rr in rrs],
                       [[m] + [cell.get((m, rr), "–") for rr in rrs] for m in labels]))


def cost_text(algo, safe_runs, header, tasks, cols):
    """Fig. 6, second row: the cumulative cost of all training episodes at the end of each run."""
    cost = {}
    for r in safe_runs:
        cost.setdefault((r["task"], r["rr"], r["method"]), []).append(float(r["progress"]["cumulative_cost"][-1]))
    rows = [[t] + [fmt(float(np.mean(cost[t, rr, m]))) if (t, rr, m) in cost else "–" for rr, m in cols]
            for t in tasks]
    return (f"## {algo}: cumulative training cost per task (Fig. 6, second row)\n\nMean over seeds of the "
            "cumulative cost of all training episodes at the end of the run.\n\n" + md_table(header, rows))


SAFETY_FIELDS = ["task", "rr", "method", "seed", "final_return", "test_cost", "train_cost_last10",
                 "train_cost_2nd_half", "cumulative_cost", "lambda_last10", "lambda_max", "cvar_last10", "met",
                 "critic_cvar", "cvar_under_met"]


def safety_rows(run, last=10):
    """One safe run from its own logs: the final test return; the test cost per episode, mean over evaluations;
    the training cost per episode and the members' mean lambda and the minibatch CVaR over the last `last`
    episodes (lambda's maximum over the run), and the training cost per episode over the run's second half; the discounted cost met from the evaluations' first states and the
    critic's CVaR there, means over evaluations, and the fraction of evaluations where the CVaR was under it."""
    e, p = run["evals"], run["progress"]
    lam = lambda_mean(p)
    lam = np.full(len(p["global_step"]), np.nan) if lam is None else lam
    tail = slice(-last, None)
    met, cvar = e.get("discounted_cost"), e.get("critic_cvar")
    return {"task": run["task"], "rr": rr_text(run["rr"]), "method": run["method"], "seed": run["seed"],
            "final_return": float(e["return_mean"][-1]), "test_cost": float(np.mean(e["cost_mean"])),
            "train_cost_last10": float(np.mean(p["episodic_cost"][tail])),
            "train_cost_2nd_half": float(np.mean(p["episodic_cost"][p["global_step"] > run["total"] / 2])),
            "cumulative_cost": float(p["cumulative_cost"][-1]), "lambda_last10": float(np.mean(lam[tail])),
            "lambda_max": float(np.max(lam)), "cvar_last10": float(np.mean(p["cvar"][tail])) if "cvar" in p else None,
            "met": float(np.mean(met)) if met is not None else None,
            "critic_cvar": float(np.mean(cvar)) if cvar is not None else None,
            "cvar_under_met": float(np.mean(cvar < met)) if cvar is not None and met is not None else None}


def safety_text(algo, safe_runs, args):
    """Per safe run what docs/safe's claims rest on (safety_rows); safety_runs.csv has the same rows."""
    rows = sorted((safety_rows(r) for r in safe_runs if len(r["progress"].get("episodic_cost", []))),
                  key=lambda r: (r["task"], r["rr"], method_order(r["method"]), str(r["seed"])))
    write_csv(os.path.join(args.out, "safety_runs.csv"), rows, SAFETY_FIELDS)
    header = ["Task", "RR", "Method", "seed", "final test return", "test cost / episode", "training cost / "
              "episode, last 10", "training cost / episode, 2nd half", "cumulative training cost", "lambda, last 10 (max)", "minibatch CVaR, last 10",
              "cost-to-go met / critic CVaR at the first state", "evaluations with CVaR < met"]
    cells = [[r["task"], r["rr"], r["method"], r["seed"], fmt(r["final_return"], 2), fmt(r["test_cost"], 1),
              fmt(r["train_cost_last10"], 1), fmt(r["train_cost_2nd_half"], 1), fmt(r["cumulative_cost"], 0),
              f"{fmt(r['lambda_last10'], 2)} ({fmt(r['lambda_max'], 2)})", fmt(r["cvar_last10"], 2),
              f"{fmt(r['met'], 2)} / {fmt(r['critic_cvar'], 2)}", fmt(r["cvar_under_met"], 2)] for r in rows]
    return (f"## {algo}: the constraint per run\n\nFrom each run's own logs: test cost and the critic at the "
            "evaluations' first states (evals.csv, means over evaluations), training cost, lambda (mean over "
            "members) and the critic's CVaR on the minibatches over the last 10 training episodes, training cost over the "
            "second half of the run (progress.csv)."
            f"\n\n" + md_table(header, cells))


# --- collapse (Sec. 4.3): retention after every reset, per reset, per run, per task and method, per method
def collapse_section(runs, randoms, args):
    best = {t: float(max(np.nanmax(r["evals"]["return_mean"]) for r in rs)) for (t,), rs in group(runs, "task").items()}
    norm_text = ("## Normalisation of the collapse table\n\nReturns are mapped to [0, 1] between a random policy's "
                 "score (0) and the best evaluation return seen for the task in these runs (1), clipped.\n\n"
                 + md_table(["Task", "random score", "source", "best seen"],
                            [[t, fmt(randoms[t][0]), randoms[t][1], fmt(best[t])] for t in sorted(randoms)]))
    write_text(os.path.join(args.out, "normalisation.md"), norm_text)
    reset_rows, run_rows = retention_rows(runs, randoms, best, args)
    write_csv(os.path.join(args.out, "collapse_resets.csv"), reset_rows,
              ["dir", "algo", "task", "rr", "method", "seed", "member", "reset_step", "before_step", "before",
               "before_norm", "after_step", "after_min", "after_norm", "retention"])
    text = collapse_text(reset_rows, args) + "\n" + norm_text
    write_text(os.path.join(args.out, "collapse.md"), text)
    write_text(os.path.join(args.out, "collapse_runs.md"), "## Retention per run\n\n" + md_table(
        ["Task", "RR", "Method", "seed", "resets", "measurable", "median retention", "lowest", "collapsed", "run"],
        run_rows))
    return text


def measurable(rows):
    """The retentions of the resets that have one (finite)."""
    retention = np.array([row["retention"] for row in rows], dtype=float)
    return retention[np.isfinite(retention)]


def median_text(ok):
    return fmt(float(np.median(ok)), 2) if len(ok) else "–"


def collapsed_text(ok, args):
    return f"{int((ok < args.collapse_below).sum())}/{len(ok)}"


def retention_rows(runs, randoms, best, args):
    """collapse_resets.csv's rows (one per reset) and collapse_runs.md's (one per run)."""
    reset_rows, run_rows = [], []
    for r in sorted(runs, key=lambda r: (r["algo"], r["task"], r["rr"], method_order(r["method"]), str(r["seed"]))):
        rows = retention_per_reset(r["evals"]["global_step"], r["evals"]["return_mean"], r["resets"],
                                   randoms[r["task"]][0], best[r["task"]], args.window)
        for row, member in zip(rows, r["reset_members"]):
            reset_rows.append({"dir": r["dir"], "algo": r["algo"], "task": r["task"], "rr": r["rr"],
                               "method": r["method"], "seed": r["seed"], "member": int(member), **row})
        ok = measurable(rows)
        run_rows.append([r["task"], rr_text(r["rr"]), r["method"], r["seed"], len(rows), len(ok), median_text(ok),
                         fmt(float(ok.min()), 2) if len(ok) else "–", int((ok < args.collapse_below).sum()),
                         os.path.relpath(r["dir"])])
    return reset_rows, run_rows


def collapse_text(reset_rows, args):
    overall, summary = [], []
    for (method,), rows in sorted(group(reset_rows, "method").items(), key=lambda kv: method_order(kv[0][0])):
        ok = measurable(rows)
        overall.append([method, len(rows), len(ok), median_text(ok), collapsed_text(ok, args)])
    for (task, rr, method), rows in sorted(group(reset_rows, "task", "rr", "method").items(),
                                           key=lambda kv: (kv[0][0], kv[0][1], method_order(kv[0][2]))):
        ok = measurable(rows)
        summary.append([task, rr_text(rr), method, len({row["dir"] for row in rows}), len(rows), len(ok),
                        median_text(ok), collapsed_text(ok, args)])
    window = f"{args.window} env steps or the next reset, whichever comes first" if args.window else "the next reset"
    return ("## Collapse after resets\n\nRetention of a reset = lowest normalised evaluation return after the "
            f"reset, up to {window}, divided by the last normalised evaluation return at or before it (1 = nothing "
            "lost, 0 = back to random); an evaluation at the step of a reset measures the agent before it (the "
            f"scripts evaluate before the resets of a step). Collapsed = retention below {args.collapse_below:g}. "
            "Resets without an evaluation before them "
            "or in their window, or with a return at the random level before them, are not measurable.\n\n"
            "Median per method, all tasks:\n\n"
            + md_table(["Method", "resets", "measurable", "median retention", "collapsed"], overall)
            + "\nPer task and replay ratio:\n\n"
            + md_table(["Task", "RR", "Method", "runs", "resets", "measurable", "median retention", "collapsed"],
                       summary))


# --- learning curves (Fig. 3) and selection probabilities (Fig. 4b)
def figure_sections(runs, plt, args):
    page = ["## Learning curves\n\nMean over seeds, 95% bootstrap band over seeds, dashed lines at the "
            "resets (in the colour of the method).\n"]
    for (task, rr), rs in sorted(group(runs, "task", "rr").items()):
        by_method = {m: g for (m,), g in sorted(group(rs, "method").items(), key=lambda kv: method_order(kv[0][0]))}
        name = f"curves_{slug(task)}_rr{rr_text(rr)}.png"
        plot_curves(plt, os.path.join(args.out, name), task, rr, by_method, args)
        page.append(f"![{task} RR {rr_text(rr)}]({name})\n")
        if any("critic_cvar" in r["evals"] or "lambda_0" in r["progress"] for r in rs):
            name = f"critic_{slug(task)}_rr{rr_text(rr)}.png"
            plot_critic(plt, os.path.join(args.out, name), task, rr, by_method, args)
            page.append("The safety critic and the multiplier: the discounted cost met from the evaluation "
                        "episodes' first states (solid) against the critic's CVaR (dashed) and Q_c (dotted) there; "
                        "the critic's CVaR on the training minibatches against the budget d the multiplier "
                        f"compares it with; lambda, the mean over members.\n\n![critic {task}]({name})\n")
    ensembles = [(k, g) for k, g in sorted(group(runs, "task", "rr", "method").items())
                 if int(g[0]["config"]["num_members"]) > 1 and any("p_select_0" in r["progress"] for r in g)]
    if ensembles:
        page.append("## Empirical selection probability (Fig. 4b)\n\nFraction of the policy's steps in which each "
                    f"member's proposal was taken, in {args.bins} time bins, mean over seeds; dashed lines at that "
                    "member's resets.\n")
    for (task, rr, method), rs in ensembles:
        name = f"p_select_{slug(task)}_rr{rr_text(rr)}_{slug(method)}.png"
        plot_p_select(plt, os.path.join(args.out, name), task, rr, method, rs, args)
        page.append(f"![p_select {method} {task}]({name})\n")
    return page


def main(argv=None):
    args = parse_args(argv)
    try:
        out = report(args)
    except ReportError as e:  # bad input found while reading the runs: one line and exit status 2, as argparse's
        print(f"report.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    except OSError as e:  # writing the report (reading the runs raises ReportError): a read-only --out, a full disk
        why = f"{e.strerror}: {e.filename}" if e.filename else str(e)
        print(f"report.py: error: cannot write the report into {args.out} ({why})", file=sys.stderr)
        sys.exit(2)
    print(f"report.py: wrote {out}/report.md", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
