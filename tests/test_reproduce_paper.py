"""Table 1 of the OSRL paper as data, our episodes in its layout, and scripts/reproduce_paper.py."""

from __future__ import annotations

import math
import re
import runpy
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from osrl_arena.env.tasks import get_task
from osrl_arena.leaderboard.io import load_episodes
from osrl_arena.leaderboard.paper_table import (
    DEFENDERS,
    EXTRA_DEFENDERS,
    PAPER,
    PAPER_TASKS,
    check_claims,
    markdown_table,
    ours_table,
    paper_eps,
    paper_table,
)
from osrl_arena.tournament.store import COLUMNS, Store

REPO = Path(__file__).resolve().parents[1]
PAPER_TEXT = "paper/osrl-observation-shielding.txt"  # in ../shared (the conftest's shared fixture)
TASK = "InvertedPendulum-v5"
DDPG, SA = "ddpg-invertedpendulum", "sa-ddpg-invertedpendulum"


# --- the paper's numbers ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("task", "eps", "rate", "defender", "value"),
    [
        ("Hopper-v5", 1.0, 0.25, "OSRL", 2423.49),
        ("Ant-v5", 0.2, 1.0, "SA-DDPG", 1980.50),
        ("Reacher-v5", 7.5, 1.0, "OSRL", -7.24),
        ("InvertedPendulum-v5", 1.5, 0.75, "SA-DDPG", 41.8),
        ("InvertedPendulum-v5", 0.3, 0.5, "DDPG", 987.29),
        ("Hopper-v5", 2.5, 0.75, "DDPG", 84.074),
        ("Hopper-v5", 0.075, 0.0, "OSRL", 3375.16),
        ("Ant-v5", 2.5, 0.5, "OSRL", 1201.99),
        ("Ant-v5", 1.0, 0.75, "OSRL", 923.29),
        ("Reacher-v5", 2.5, 0.25, "OSRL", -4.12),
    ],
)
def test_paper_values_spot_checks(task: str, eps: float, rate: float, defender: str, value: float) -> None:
    assert PAPER[(task, eps, rate, defender)] == value


def test_paper_grid_complete_and_eps_match_task_registry() -> None:
    assert PAPER_TASKS == ("InvertedPendulum-v5", "Ant-v5", "Hopper-v5", "Reacher-v5")
    assert len(PAPER) == 4 * 3 * 5 * 3
    for task in PAPER_TASKS:
        assert paper_eps(task) == get_task(task).paper_eps
    table = paper_table()
    assert list(table.columns) == list(DEFENDERS) and len(table) == 4 * 3 * 5
    assert table.loc[("Hopper-v5", 1.0, 0.25), "OSRL"] == 2423.49


def test_paper_values_match_the_papers_text_everywhere(shared) -> None:
    """Every number of Table 1 in the paper's text (rows '0%' .. '100%', tasks in order) is in PAPER."""
    text = shared(PAPER_TEXT).read_text()  # skips where ../shared is missing, fails under CI=true
    rows = re.findall(r"(?m)^(\d+)%\t(.*)$", text[text.index("Table 1:") :])
    assert len(rows) == 4 * 5
    for i, (pct, rest) in enumerate(rows):
        task, rate = PAPER_TASKS[i // 5], int(pct) / 100
        values = [float(v) for v in rest.split("\t") if v.strip()]
        expected = [PAPER[(task, e, rate, d)] for e in paper_eps(task) for d in DEFENDERS]
        assert values == expected, (task, rate)


# --- a small hand-made store --------------------------------------------------------------------------------


def _row(victim: str, attacker: str, shield: str, eps: float, rate: float, episode: int, ret: float,
         tournament: str = "paper", task: str = TASK) -> dict:
    row = {c: 0 for c, _ in COLUMNS}
    row.update(tournament=tournament, task=task, victim=victim, attacker=attacker, shield=shield, eps=eps,
               attack_rate=rate, schedule="bernoulli", max_episode_steps=0, burst_length=10.0, episode=episode,
               seed=episode, length=1000, versions={}, victim_sha256="", shield_id=shield, shield_sha256="",
               attacker_id=attacker)
    row["return"] = ret
    return row


CELLS = [  # (victim, attacker, shield, eps, rate, returns)
    (DDPG, "none", "passthrough", 0.3, 0.0, [1000.0, 1000.0]),
    (SA, "none", "passthrough", 0.3, 0.0, [1000.0, 1000.0]),
    (DDPG, "none", "osrl-paper", 0.3, 0.0, [1000.0, 1000.0]),
    (DDPG, "fgsm-critic", "passthrough", 0.3, 0.25, [10.0, 20.0, 30.0]),
    (SA, "fgsm-critic", "passthrough", 0.3, 0.25, [900.0, 1000.0]),
    (DDPG, "fgsm-critic", "osrl-paper", 0.3, 0.25, [500.0, 700.0]),
    (DDPG, "fgsm-critic", "passthrough", 1.5, 1.0, [5.0]),
    # Not Table 1: another attacker, another shield, a victim of neither kind.
    (DDPG, "uniform", "passthrough", 0.3, 0.25, [-1e6, -1e6]),
    (DDPG, "fgsm-critic", "osrl-projected", 0.3, 0.25, [-1e6, -1e6]),
    ("td3-invertedpendulum", "fgsm-critic", "passthrough", 0.3, 0.25, [-1e6]),
]


@pytest.fixture
def store(tmp_path: Path) -> Path:
    db = tmp_path / "paper.db"
    s = Store(db)
    for i, (v, a, sh, eps, rate, rets) in enumerate(CELLS):
        s.write_cell([_row(v, a, sh, eps, rate, k, r) for k, r in enumerate(rets)], "paper", f"c{i}", 0.0, "local")
    # Another tournament's copy of a cell: the script must not pool it into the paper's.
    s.write_cell([_row(DDPG, "fgsm-critic", "passthrough", 0.3, 0.25, 0, -1e6, tournament="quick")], "quick", "q", 0.0, "local")
    s.close()
    return db


def test_ours_table_cells(store: Path) -> None:
    df = load_episodes(store)
    t = ours_table(df[df["tournament"] == "paper"])
    assert list(t.index.names) == ["task", "eps", "attack_rate"]
    assert list(t.columns.get_level_values(0).unique()) == list(DEFENDERS)
    # The full grid of the task: its three paper eps x the five rates.
    assert len(t) == 3 * 5 and set(t.index.get_level_values("eps")) == {0.3, 1.5, 5.0}
    cell = t.loc[(TASK, 0.3, 0.25)]
    assert cell[("DDPG", "mean")] == 20.0 and cell[("DDPG", "std")] == 10.0 and cell[("DDPG", "n")] == 3
    assert cell[("SA-DDPG", "mean")] == 950.0 and cell[("SA-DDPG", "n")] == 2
    assert cell[("OSRL", "mean")] == 600.0 and cell[("OSRL", "n")] == 2
    clean = t.loc[(TASK, 0.3, 0.0)]
    assert all(clean[(d, "mean")] == 1000.0 and clean[(d, "n")] == 2 for d in DEFENDERS)
    lone = t.loc[(TASK, 1.5, 1.0)]
    assert lone[("DDPG", "mean")] == 5.0 and lone[("DDPG", "n")] == 1 and math.isnan(lone[("DDPG", "std")])
    missing = t.loc[(TASK, 5.0, 0.5)]
    assert all(missing[(d, "n")] == 0 and math.isnan(missing[(d, "mean")]) for d in DEFENDERS)
    assert (t.xs("mean", axis=1, level="stat").fillna(0) > -1e5).all().all()  # no decoy row got in


def test_td3_victims_stand_in_only_where_a_task_has_no_ddpg(store: Path) -> None:
    """Ant's td3-*/sa-td3-* fill its DDPG/SA-DDPG/OSRL columns; InvertedPendulum's td3 decoy stays out."""
    s = Store(store)
    ant = [("td3-ant", "none", "passthrough", 0.0, [900.0]), ("sa-td3-std-ant", "none", "passthrough", 0.0, [800.0]),
           ("td3-ant", "fgsm-critic", "osrl-paper", 0.25, [700.0, 500.0]),
           ("sa-td3-std-ant", "fgsm-critic", "osrl-paper", 0.25, [-1e6])]  # an SA victim is never OSRL
    for i, (v, a, sh, rate, rets) in enumerate(ant):
        rows = [_row(v, a, sh, 0.2, rate, k, r, task="Ant-v5") for k, r in enumerate(rets)]
        s.write_cell(rows, "paper", f"ant{i}", 0.0, "local")
    s.close()
    df = load_episodes(store)
    t = ours_table(df[df["tournament"] == "paper"])
    clean = t.loc[("Ant-v5", 0.2, 0.0)]
    assert clean[("DDPG", "mean")] == 900.0 and clean[("SA-DDPG", "mean")] == 800.0
    assert t.loc[("Ant-v5", 0.2, 0.25), ("OSRL", "mean")] == 600.0
    assert t.loc[("Ant-v5", 0.2, 0.25), ("OSRL", "n")] == 2
    assert t.loc[(TASK, 0.3, 0.25), ("DDPG", "mean")] == 20.0  # td3-invertedpendulum's -1e6 not pooled in


def test_ours_table_attacker_is_a_parameter(store: Path) -> None:
    df = load_episodes(store)
    t = ours_table(df[df["tournament"] == "paper"], attacker="uniform")
    assert t.loc[(TASK, 0.3, 0.25), ("DDPG", "mean")] == -1e6
    assert t.loc[(TASK, 0.3, 0.25), ("OSRL", "n")] == 0
    assert t.loc[(TASK, 0.3, 0.0), ("OSRL", "mean")] == 1000.0  # clean rows whatever the attacker


def test_markdown_table(store: Path) -> None:
    df = load_episodes(store)
    md = markdown_table(df[df["tournament"] == "paper"])
    sections = md.split("### ")
    assert [s.splitlines()[0] for s in sections[1:]] == list(PAPER_TASKS)
    pend = sections[1]
    lines = [ln for ln in pend.splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| Attack rate | ε = 0.3 DDPG | ε = 0.3 SA-DDPG | ε = 0.3 OSRL | ε = 1.5 DDPG")
    rows = {ln.split(" | ")[0][2:]: [c.strip() for c in ln.strip("| ").split(" | ")[1:]] for ln in lines[1:]}
    assert list(rows) == ["0%", "25%", "50%", "75%", "100%"]
    assert rows["0%"][:3] == ["1000.0 ± 0.0 (1000)"] * 3
    assert rows["25%"][:3] == ["20.00 ± 10.00 (1000)", "950.0 ± 70.7 (1000)", "600.0 ± 141.4 (1000)"]
    assert rows["25%"][3] == "— (245.98)"  # ours missing, the paper's shown
    assert rows["100%"][3] == "5.00 ± 0.00 (15.41)"
    assert "DDPG = ddpg-invertedpendulum + passthrough" in pend and "OSRL = ddpg-invertedpendulum + osrl-paper" in pend
    # Paper at eps 0.3, 25%: all 1000 (OSRL ≈ DDPG); ours 600 vs 20: OSRL > DDPG, so the ordering differs.
    assert "- ε = 0.3: OSRL vs DDPG at 25% differs (ours OSRL > DDPG, paper OSRL ≈ DDPG)" in pend
    assert "OSRL vs SA-DDPG at 25% differs (ours OSRL < SA-DDPG, paper OSRL ≈ SA-DDPG)" in pend
    ant = sections[2]
    assert "- ε = 5: nothing to compare" in pend
    assert "No episodes of Ant-v5" in ant and "Agreement" not in ant and "| 100% | — (246.98) | — (1980.5) |" in ant


def test_markdown_table_tasks_and_agreement() -> None:
    """An agreeing ordering, a task subset, and a task that is not in Table 1 (its paper side is —)."""
    rows = [_row("ddpg-hopper", "fgsm-critic", sh, 1.0, 0.25, k, r, task="Hopper-v5")
            for sh, rets in (("passthrough", [600.0, 700.0]), ("osrl-paper", [2400.0, 2500.0])) for k, r in enumerate(rets)]
    rows += [_row("ddpg-walker", "none", "passthrough", 0.5, 0.0, 0, 3000.0, task="Walker2d-v5")]
    df = pd.DataFrame(rows)
    md = markdown_table(df, tasks=["Hopper-v5", "Walker2d-v5"])
    assert "### Hopper-v5" in md and "### Ant-v5" not in md
    assert "- ε = 1: OSRL vs DDPG at 25% agrees (ours OSRL > DDPG, paper OSRL > DDPG)" in md
    assert "1/1 vs DDPG" in md
    walker = md.split("### Walker2d-v5")[1]
    assert "3000.0 ± 0.0 (—)" in walker and "| 25% | — | — | — |" in walker


# --- the script -------------------------------------------------------------------------------------------


def test_script_writes_the_table(store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    script = runpy.run_path(str(REPO / "scripts" / "reproduce_paper.py"))
    out = tmp_path / "table.md"
    assert script["main"](["--db", str(store), "--out", str(out)]) == 0
    text = out.read_text()
    assert text in capsys.readouterr().out
    assert "20.00 ± 10.00 (1000)" in text and "-1000000" not in text  # the "quick" row is not pooled
    assert script["main"](["--db", str(store), "--episodes", "1", "--out", str(out)]) == 0
    assert "10.00 ± 0.00 (1000)" in out.read_text()  # episode 0 only
    assert script["main"](["--db", str(store), "--tournament", "nope"]) == 2
    assert "no rows of tournament 'nope'" in capsys.readouterr().err


def test_script_run_plays_the_preset(store: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    calls = []

    def fake_run(cmd: list[str], check: bool = False) -> subprocess.CompletedProcess:
        calls.append(cmd)
        if "--preset" not in cmd:
            calls.append(Path(cmd[cmd.index("tournament") + 1]).read_text())
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(subprocess, "run", fake_run)
    script = runpy.run_path(str(REPO / "scripts" / "reproduce_paper.py"))
    assert script["main"](["--db", str(store), "--run"]) == 0
    assert calls[0][-5:] == ["tournament", "--preset", "paper", "--db", str(store)]
    assert re.search(r"paper tournament: \d+\.\d s wall time", capsys.readouterr().err)
    assert script["main"](["--db", str(store), "--run", "--episodes", "2"]) == 0
    config = calls[2]
    assert re.search(r"(?m)^episodes = 2$", config) and 'name = "paper"' in config


def test_released_agents_fill_the_columns_first_and_layout_variants_take_the_papers_row(store: Path) -> None:
    """zhang2020-* (SA_DDPG's released agents) outrank the victims trained here; sa_ddpg/Ant-v5 is Ant's row;
    the SGLD and calibrated-OSRL columns, CIs and the claims come along."""
    s = Store(store)
    released = [
        ("zhang2020-ddpg-invertedpendulum", "none", "passthrough", 0.3, 0.0, [1000.0, 1000.0]),
        ("zhang2020-ddpg-invertedpendulum", "fgsm-critic", "passthrough", 0.3, 0.25, [400.0, 600.0]),
        ("zhang2020-sa-ddpg-sgld-invertedpendulum", "fgsm-critic", "passthrough", 0.3, 0.25, [990.0, 1000.0]),
        ("zhang2020-ddpg-invertedpendulum", "fgsm-critic", "osrl-calibrated", 0.3, 0.25, [800.0, 900.0]),
        ("zhang2020-ddpg-invertedpendulum", "fgsm-critic", "passthrough", 1.5, 0.25, [10.0, 20.0]),
        ("zhang2020-ddpg-invertedpendulum", "fgsm-critic", "osrl-paper", 1.5, 0.25, [900.0, 950.0]),
        (SA, "fgsm-critic", "passthrough", 1.5, 0.25, [100.0, 200.0]),
    ]
    for i, (v, a, sh, eps, rate, rets) in enumerate(released):
        s.write_cell([_row(v, a, sh, eps, rate, k, r) for k, r in enumerate(rets)], "paper", f"z{i}", 0.0, "local")
    s.write_cell([_row("zhang2020-ddpg-ant", "none", "passthrough", 0.2, 0.0, 0, 1800.0, task="sa_ddpg/Ant-v5")],
                 "paper", "ant", 0.0, "local")
    s.close()
    df = load_episodes(store)
    df = df[df["tournament"] == "paper"]
    defenders = DEFENDERS + EXTRA_DEFENDERS
    t = ours_table(df, defenders=defenders, ci=True)
    cell = t.loc[(TASK, 0.3, 0.25)]
    assert cell[("DDPG", "mean")] == 500.0  # the released agent's, not ddpg-invertedpendulum's 20
    assert cell[("SA-DDPG", "mean")] == 950.0  # no released convex rows: the trained SA-DDPG fills it
    assert cell[("SA-DDPG (SGLD)", "mean")] == 995.0 and cell[("OSRL (calibrated)", "mean")] == 850.0
    assert 400.0 <= cell[("DDPG", "lo")] <= 500.0 <= cell[("DDPG", "hi")] <= 600.0
    assert t.loc[("sa_ddpg/Ant-v5", 0.2, 0.0), ("DDPG", "mean")] == 1800.0
    text = markdown_table(df, defenders=defenders, ci=True)
    assert "### sa_ddpg/Ant-v5" in text and "### Ant-v5" not in text
    assert "1800.0 [1800.0, 1800.0] (1771.33)" in text  # ours beside the paper's Ant value
    claims = check_claims(df)
    c3 = [line for line in claims if line.startswith(f"{TASK}: C3")]
    assert len(c3) == 1 and ": held (eps 1.5: 25%: OSRL 925.0" in c3[0], claims
    c2 = [line for line in claims if line.startswith(f"{TASK}: C2")]
    assert len(c2) == 1 and ": held" in c2[0], claims  # 15 < 0.5 x 1000
    assert all((": held" in line) or ("NOT held" in line) or ("not testable" in line) for line in claims)
