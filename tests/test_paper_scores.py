"""paper/scores.csv: the paper's Table 10 (Atari-100k) and Table 11 (MiniGrid), checked cell by cell against the
tables of the paper's LaTeX source (outside the repository, in ../shared/paper; skipped where it is absent), and
its IQM and Mean rows against its per-game cells (the paper's normalisation, docs/report.md)."""
import os
import re

import numpy as np
import pytest

from conftest import ROOT, load, read_csv

REP = load("report")
TEX = os.path.join(ROOT, "..", "shared", "paper", "rde-neurips2023.tex")
CSV = os.path.join(ROOT, "paper", "scores.csv")
# The LaTeX labels of the two tables (the source numbers them 7 and 8; this project 10 and 11, docs/departures.md).
LABELS = {"10": "tab:atari", "11": "tab:minigrid"}
# The one cell the source does not print as a number: a stray "d" before Table 11's FourRooms, DQN at RR 2.
SLIPS = {("11", "FourRooms", "DQN", "2"): "d 0"}


def latex_table(tex, label):
    """The cells of the tabular of the table labelled `label`: {(row name, method, RR): cell text}."""
    start = tex.index(r"\label{" + label + "}")
    body = tex[tex.rindex(r"\begin{tabular}", 0, start):tex.rindex(r"\end{tabular}", 0, start)]
    body = re.sub(r"\\begin\{tabular\}\{[^}]*\}|\\(top|mid|bottom)rule", "", body)
    rows = [[cell.strip() for cell in line.split("&")] for line in body.split(r"\\") if line.strip()]
    rrs = [cell for cell in rows[0][1:] if cell]  # "RR & & 1 & & & 2 & & & 4 &": one RR over three columns
    assert rows[0][0] == "RR" and rows[1][0] == "Game" and len(rrs) == 3
    methods = rows[1][1:]
    cells = {}
    for row in rows[2:]:
        assert len(row) == 1 + len(methods), row
        for j, (method, text) in enumerate(zip(methods, row[1:])):
            cells[row[0], method, rrs[j // 3]] = re.sub(r"^\\textbf\{(.*)\}$", r"\1", text)
    return cells


@pytest.fixture(scope="module")
def paper_rows():
    return read_csv(CSV)


def test_every_cell_of_tables_10_and_11_is_in_the_csv_as_the_paper_prints_it(paper_rows):
    if not os.path.exists(TEX):
        pytest.skip(f"the paper's LaTeX source is not here ({os.path.normpath(TEX)}): a clone without ../shared")
    with open(TEX) as f:
        tex = f.read()
    for table, label in LABELS.items():
        printed = latex_table(tex, label)
        ours = {(r["task"], r["method"], r["replay_ratio"]): r for r in paper_rows if r["table"] == table}
        assert set(ours) == set(printed), table
        for key, text in printed.items():
            row = ours[key]
            if (table, *key) in SLIPS:
                assert text == SLIPS[table, *key] and row["score"] == "0" and "stray 'd'" in row["note"]
            else:
                assert row["score"] == text, (table, key)
                assert float(text) == float(row["score"])
    assert len(paper_rows) == 26 * 9 + 2 * 9 + 5 * 9


def test_the_csv_names_every_task_by_the_id_the_scripts_run(paper_rows):
    suites = load("sweep").SUITES
    atari = {r["env_id"] for r in paper_rows if r["table"] == "10" and r["task"] not in ("IQM", "Mean")}
    assert atari == {f"ALE/{game}-v5" for game in suites["atari"]["envs"]}
    assert {r["env_id"] for r in paper_rows if r["table"] == "11"} == set(suites["minigrid"]["envs"])
    assert all(r["env_id"] == "" for r in paper_rows if r["task"] in ("IQM", "Mean"))
    # Table 11's LavaCrossing is App. B.3's LavaCrossingS9N1; its LavaGapS7 the task App. B.3's list omits
    names = {r["task"]: r["env_id"] for r in paper_rows if r["table"] == "11"}
    assert names["LavaCrossing"] == "MiniGrid-LavaCrossingS9N1-v0" and names["LavaGapS7"] == "MiniGrid-LavaGapS7-v0"


def test_table_10s_iqm_and_mean_rows_are_of_plain_ratios_to_dqn_at_rr_1(paper_rows):
    """The IQM and Mean rows follow, within 0.05 (the paper's per-seed numbers are not printed), from the 26 printed
    games divided by DQN at RR 1: a plain ratio, Pong's negative base included. (score - random) / (DQN - random)
    cannot be what the paper did: Pong's DQN at RR 1, -20.7, is the random score."""
    cells = {(r["task"], r["method"], float(r["replay_ratio"])): float(r["score"]) for r in paper_rows
             if r["table"] == "10"}
    games = sorted({task for task, _, _ in cells} - {"IQM", "Mean"})
    assert len(games) == 26 and cells["Pong", "DQN", 1.0] == REP.ATARI_RANDOM["pong"]
    for method in ["DQN", "SR+DQN", "RDE+DQN"]:
        for rr in [1.0, 2.0, 4.0]:
            ratio = np.array([cells[g, method, rr] / cells[g, "DQN", 1.0] for g in games])
            assert REP.iqm(ratio) == pytest.approx(cells["IQM", method, rr], abs=0.05), (method, rr)
            assert ratio.mean() == pytest.approx(cells["Mean", method, rr], abs=0.05), (method, rr)


def test_rde_dqn_runs_each_task_under_the_csvs_id_and_for_the_protocols_length(paper_rows):
    """A run's config.json holds rde_dqn.py's env_id and total_timesteps, which report.py matches the CSV by: every
    game by the paper's printed name, and every MiniGrid id, resolve to the CSV's id with the protocol's length."""
    dqn = load("rde_dqn")
    for row in paper_rows:
        if row["env_id"] and row["method"] == "DQN" and row["replay_ratio"] == "1":
            args = dqn.parse_args(["--env", row["task"] if row["table"] == "10" else row["env_id"]])
            assert (args.env_id, args.total_timesteps) == (row["env_id"], REP.PROTOCOL_STEPS[row["table"]]), row
