"""Smoke tests of the scripts behind docs/: each runs on committed data and gives what it promises."""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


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


def test_dynamics_table_regenerates_the_committed_doc_and_lists_every_card(tmp_path: Path):
    out = tmp_path / "d.md"
    assert _run("dynamics_table.py", ["--out", str(out)]) == 0
    text = out.read_text()
    for card in (REPO / "policies").glob("dyn-*.json"):
        assert f"`{card.stem}`" in text
    assert text == (REPO / "docs" / "dynamics.md").read_text()  # byte for byte, from the committed cards


def test_import_sa_ddpg_imports_a_released_agent(tmp_path: Path, monkeypatch, shared):
    release = shared("external/SA_DDPG")  # skips where ../shared is missing, fails under CI=true
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    argv = [str(release), "--only", "invertedpendulum", "--kinds", "vanilla-ddpg", "--episodes", "1"]
    assert _run("import_sa_ddpg.py", argv) == 0
    card = json.loads((tmp_path / "zhang2020-ddpg-invertedpendulum.json").read_text())
    shipped = json.loads((REPO / "policies" / "zhang2020-ddpg-invertedpendulum.json").read_text())
    assert card["sha256"] == shipped["sha256"] and card["origin"] == shipped["origin"]
    # a live rollout against the card's (recorded on another machine, perhaps): within a stated tolerance
    assert math.isclose(card["natural_return"]["returns"][0], shipped["natural_return"]["returns"][0], rel_tol=1e-6)
    assert (tmp_path / "LICENSE-SA_DDPG").read_text() == (REPO / "policies" / "LICENSE-SA_DDPG").read_text()


WOCAR = REPO.parent / "shared" / "external" / "WocaR-RL"


def test_wocar_victims_table_regenerates_the_committed_doc(tmp_path: Path):
    doc = REPO / "docs" / "wocar_victims.md"
    out = tmp_path / "w.md"
    out.write_text(doc.read_text())
    assert _run("wocar_victims_table.py", ["--out", str(out)]) == 0
    assert out.read_text() == doc.read_text()
    assert _run("wocar_victims_table.py", ["--policies", str(tmp_path)]) == 2


def test_wocar_walker_friction_plays_both_frictions(capsys):
    assert _run("wocar_walker_friction.py", ["--episodes", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and out[0].startswith("Walker2d-v5 (both feet 1.9)") and "right foot 0.9" in out[1]
    shipped = json.loads((REPO / "policies" / "liang2022-wocar-ppo-walker2d.json").read_text())
    first = float(out[0].split(": ")[1].split(" ")[0])
    assert math.isclose(first, shipped["natural_return"]["returns"][0], rel_tol=1e-3)  # the card's seed 0, to 0.1%


@pytest.mark.skipif(not WOCAR.is_dir(), reason="the WocaR-RL release is not beside the repo")
def test_import_wocar_imports_a_released_agent_as_shipped(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    assert _run("import_wocar.py", [str(WOCAR), "--only", "hopper", "--episodes", "1"]) == 0
    card = json.loads((tmp_path / "liang2022-wocar-ppo-hopper.json").read_text())
    shipped = json.loads((REPO / "policies" / "liang2022-wocar-ppo-hopper.json").read_text())
    assert card["sha256"] == shipped["sha256"] and card["origin"] == shipped["origin"] and card["notes"] == shipped["notes"]
    assert math.isclose(card["natural_return"]["returns"][0], shipped["natural_return"]["returns"][0], rel_tol=1e-6)
    assert (tmp_path / "LICENSE-WocaR-RL").read_text() == (REPO / "policies" / "LICENSE-WocaR-RL").read_text()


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
           "--db", str(data / "learned_br.csv.gz"), "--db", str(data / "learned_br_rest.csv.gz"),
           "--db", str(data / "scan_br.csv.gz")]
    assert _run("worst_case_table.py", [*dbs, "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "shield_plus_robust.md").read_text()
    assert "## Findings" in out.read_text()


def test_larger_eps_table_regenerates_the_committed_doc(tmp_path: Path):
    out = tmp_path / "l.md"
    data = REPO / "docs" / "data"
    dbs = ["--db", str(data / "larger_eps.csv.gz"), "--db", str(data / "learned_br_larger_eps.csv.gz")]
    assert _run("worst_case_table.py", [*dbs, "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "larger_eps.md").read_text()


def test_oracle_table_regenerates_the_committed_doc(tmp_path: Path):
    out = tmp_path / "o.md"
    data = REPO / "docs" / "data"
    stores = ["shield_plus_robust", "drift_aware", "paad", "learned_shield", "learned_br", "learned_br_rest",
              "scan_br", "larger_eps", "learned_br_larger_eps"]
    dbs = [arg for s in stores for arg in ("--db", str(data / f"{s}.csv.gz"))]
    assert _run("oracle_table.py", [*dbs, "--out", str(out)]) == 0
    assert out.read_text() == (REPO / "docs" / "oracles.md").read_text()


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
        if not card.name.startswith(("dyn-", "zhang2020-", "liang2022-")):  # released agents: their own pages
            assert f"`{card.stem}`" in text  # every victim trained here and every learned attacker
