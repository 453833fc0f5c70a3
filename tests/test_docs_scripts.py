"""Smoke tests of the scripts behind docs/: each runs on committed data and gives what it promises."""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RELEASE = REPO.parent / "shared" / "external" / "SA_DDPG"


def _run(script: str, argv: list[str]) -> int:
    old = sys.argv
    sys.argv = [script, *argv]
    try:
        return runpy.run_path(str(REPO / "scripts" / script), run_name="not_main")["main"](argv)
    finally:
        sys.argv = old


def test_sa_ddpg_table_regenerates_the_committed_table(tmp_path: Path):
    out = tmp_path / "t.md"
    assert _run("sa_ddpg_table.py", ["--db", str(REPO / "docs" / "data" / "sa_ddpg_table.csv.gz"), "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "sa_ddpg_table.md").read_text()


def test_sa_ddpg_table_refuses_a_missing_store(tmp_path: Path, capsys):
    assert _run("sa_ddpg_table.py", ["--db", str(tmp_path / "none.db")]) == 2
    assert "not found" in capsys.readouterr().err


def test_dynamics_table_lists_every_card(tmp_path: Path):
    out = tmp_path / "d.md"
    assert _run("dynamics_table.py", ["--out", str(out)]) == 0
    text = out.read_text()
    for card in (REPO / "policies").glob("dyn-*.json"):
        assert f"`{card.stem}`" in text


@pytest.mark.skipif(not RELEASE.is_dir(), reason="the SA_DDPG release is not beside the repo")
def test_import_sa_ddpg_imports_a_released_agent(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    argv = [str(RELEASE), "--only", "invertedpendulum", "--kinds", "vanilla-ddpg", "--episodes", "1"]
    assert _run("import_sa_ddpg.py", argv) == 0
    card = json.loads((tmp_path / "zhang2020-ddpg-invertedpendulum.json").read_text())
    shipped = json.loads((REPO / "policies" / "zhang2020-ddpg-invertedpendulum.json").read_text())
    assert card["sha256"] == shipped["sha256"] and card["origin"] == shipped["origin"]
    # a live rollout against the card's (recorded on another machine, perhaps): within a stated tolerance
    assert math.isclose(card["natural_return"]["returns"][0], shipped["natural_return"]["returns"][0], rel_tol=1e-6)
    assert (tmp_path / "LICENSE-SA_DDPG").read_text() == (REPO / "policies" / "LICENSE-SA_DDPG").read_text()


def test_table1_and_its_claims_regenerate_from_the_committed_rows(tmp_path: Path):
    table, claims = tmp_path / "t1.md", tmp_path / "c.txt"
    argv = ["--db", str(REPO / "docs" / "data" / "paper.csv.gz"), "--extra", "--ci", "--out", str(table),
            "--claims", str(claims)]
    assert _run("reproduce_paper.py", argv) == 0
    assert table.read_text() == (REPO / "docs" / "table1.md").read_text()
    assert claims.read_text() == (REPO / "docs" / "table1_claims.txt").read_text()


def test_drift_table_regenerates_the_committed_doc(tmp_path: Path):
    data = REPO / "docs" / "data" / "drift_shield.csv.gz"
    if not data.exists():  # pragma: no cover - committed with the doc
        pytest.skip("docs/data/drift_shield.csv.gz not committed")
    out = tmp_path / "d.md"
    assert _run("drift_table.py", ["--db", str(data), "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "drift_shield.md").read_text()


def test_halves_table_regenerates_the_committed_doc(tmp_path: Path, capsys):
    out = tmp_path / "h.md"
    assert _run("halves_table.py", ["--db", str(REPO / "docs" / "data" / "halves.csv.gz"), "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "halves.md").read_text()
    assert _run("halves_table.py", ["--db", str(tmp_path / "none.db")]) == 2
    assert "halves_table: error" in capsys.readouterr().err


def test_worst_case_table_regenerates_the_committed_doc(tmp_path: Path):
    out = tmp_path / "w.md"
    data = REPO / "docs" / "data"
    dbs = ["--db", str(data / "shield_plus_robust.csv.gz"), "--db", str(data / "drift_aware.csv.gz"),
           "--db", str(data / "paad.csv.gz"), "--db", str(data / "learned_shield.csv.gz"),
           "--db", str(data / "learned_br.csv.gz"), "--db", str(data / "learned_br_rest.csv.gz")]
    assert _run("worst_case_table.py", [*dbs, "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "shield_plus_robust.md").read_text()
    assert "## Findings" in out.read_text()


def test_larger_eps_table_regenerates_the_committed_doc(tmp_path: Path):
    out = tmp_path / "l.md"
    data = REPO / "docs" / "data"
    dbs = ["--db", str(data / "larger_eps.csv.gz"), "--db", str(data / "learned_br_larger_eps.csv.gz")]
    assert _run("worst_case_table.py", [*dbs, "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "larger_eps.md").read_text()


def test_psro_table_regenerates_the_committed_doc(tmp_path: Path):
    out = tmp_path / "p.md"
    argv = ["--config", str(REPO / "experiments" / "psro" / "invertedpendulum.toml"),
            "--db", str(REPO / "docs" / "data" / "psro_invertedpendulum.csv.gz"), "--out", str(out)]
    assert _run("psro_table.py", argv) == 0
    assert out.read_text() == (REPO / "docs" / "psro.md").read_text()


def test_results_page_regenerates_from_the_cards_and_rows(tmp_path: Path):
    out = tmp_path / "results.md"
    assert _run("results_tables.py", ["--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "results.md").read_text()
    text = out.read_text()
    for card in (REPO / "policies").glob("*.json"):
        if not card.name.startswith(("dyn-", "zhang2020-")):
            assert f"`{card.stem}`" in text  # every victim trained here and every learned attacker
