"""The results store answers only the question asked: probes of issue 15, one test each.

Stale rows (seed, eps unit, artifacts), keys that cannot repeat (NaN), files the store did not create,
read-only stores, and two runs sharing one store.
"""

from __future__ import annotations

import dataclasses
import shutil
import sqlite3
import subprocess
import sys
import textwrap
import time
import tomllib

import pytest

from osrl_arena.errors import ArenaError
from osrl_arena.tournament import store as store_mod
from osrl_arena.tournament.config import parse
from osrl_arena.tournament.runner import run_tournament
from osrl_arena.tournament.store import Store

CONFIG = textwrap.dedent("""
    name = "trust"
    episodes = 2
    seed = 3

    [[block]]
    task = "InvertedPendulum-v5"
    victims = ["ddpg-invertedpendulum"]
    attackers = ["none", "uniform"]
    shields = ["passthrough", "osrl-paper"]
    eps = [0.3]
    attack_rates = [1.0]
    max_episode_steps = 30
""")


@pytest.fixture(scope="module")
def played(tmp_path_factory):
    db = tmp_path_factory.mktemp("trust") / "ref.db"
    t = parse(tomllib.loads(CONFIG))
    run_tournament(t, str(db), workers=1, progress=False)
    return db, t


def _copy(played, tmp_path):
    db = tmp_path / "copy.db"
    shutil.copyfile(played[0], db)
    return db


def _sql(db, query, *args):
    con = sqlite3.connect(db)
    try:
        with con:
            return con.execute(query, args).fetchall()
    finally:
        con.close()


def test_rows_record_the_dynamics_model_s_sha256(played):
    from osrl_arena.dynamics.artifact import artifact_stem, read_card
    from osrl_arena.shields.presets import make_shield

    db, _ = played
    rows = _sql(db, "SELECT DISTINCT victim, shield, shield_sha256 FROM episodes")
    shielded = [(v, s, sha) for v, s, sha in rows if s != "passthrough"]
    assert shielded
    for victim, shield, sha in shielded:
        assert sha == make_shield(shield, victim).dynamics.sha256 != ""
    assert {sha for _, s, sha in rows if s == "passthrough"} == {""}
    assert read_card(artifact_stem(shielded[0][0], "mlp"))["sha256"] == shielded[0][2]  # osrl-paper's model


def test_a_changed_dynamics_model_or_learned_attacker_never_reuses_the_old_rows(played, tmp_path):
    db = _copy(played, tmp_path)
    _, t = played
    _sql(db, "UPDATE episodes SET shield_sha256 = 'beef' WHERE shield = 'osrl-paper'")
    with pytest.raises(ArenaError, match="shield osrl-paper with dynamics sha256 beef"):
        run_tournament(t, str(db), workers=1, progress=False)
    db = _copy(played, tmp_path)
    _sql(db, "UPDATE episodes SET attacker_id = 'learned:x.zip@0000' WHERE attacker = 'uniform'")
    with pytest.raises(ArenaError, match="were played by attacker learned:x.zip@0000, but the config's is uniform"):
        run_tournament(t, str(db), workers=1, progress=False)


def test_a_changed_eps_unit_plays_new_cells_beside_the_old(played, tmp_path):
    db = _copy(played, tmp_path)
    data = tomllib.loads(CONFIG.replace("ddpg-invertedpendulum", "zhang2020-ddpg-invertedpendulum"))
    raw = parse(data)
    data["block"][0]["eps_unit"] = "scale"
    scale = parse(data)
    assert {c.key for c in raw.cells}.isdisjoint(c.key for c in scale.cells)
    run_tournament(raw, str(db), workers=1, progress=False)
    summary = run_tournament(scale, str(db), workers=1, progress=False)
    assert summary["cells_played"] == len(scale.cells)  # none of the raw rows answered for the scale cells
    rows = Store(db).episodes("trust")
    zhang = rows[rows["victim"] == "zhang2020-ddpg-invertedpendulum"]
    assert sorted(zhang["eps_unit"].unique()) == ["raw", "scale"]
    assert len(zhang) == 2 * len(raw.cells) * raw.episodes


def test_rows_never_duplicate_and_nan_is_never_a_key(played, tmp_path):
    db = _copy(played, tmp_path)
    store = Store(db)
    row = store.episodes("trust").iloc[0].to_dict()
    with pytest.raises(ArenaError, match="already holds some of its episodes"):
        store.write_cell([row], "trust", "k", 0.0, "local")
    with pytest.raises(ArenaError, match="coordinate burst_length = nan cannot be a key"):
        store.write_cell([{**row, "burst_length": float("nan")}], "trust", "k", 0.0, "local")
    store.close()
    # The schema itself refuses a NULL key (what SQLite makes of a NaN), not only the writer.
    fresh = tmp_path / "fresh.db"
    Store(fresh).close()
    names = [c for c, _ in store_mod.COLUMNS]
    with pytest.raises(sqlite3.IntegrityError, match="NOT NULL"):
        _sql(fresh, f"INSERT INTO episodes ({', '.join(chr(34) + n + chr(34) for n in names)}) VALUES "
                    f"({', '.join('?' for _ in names)})", *[{**row, "burst_length": None}.get(n) for n in names])
    assert len(Store(db).episodes("trust")) == len(played[1].cells) * played[1].episodes


def test_a_file_the_store_did_not_create_is_refused_and_left_as_it_was(tmp_path):
    other = tmp_path / "other.db"
    _sql(other, "CREATE TABLE episodes (id INTEGER, what TEXT)")
    _sql(other, "INSERT INTO episodes VALUES (1, 'theirs')")
    before = other.read_bytes()
    with pytest.raises(ArenaError, match="osrl-arena did not create .tables: episodes"):
        Store(other)
    assert other.read_bytes() == before
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(ArenaError, match="not an SQLite results store"):
        Store(garbage)
    newer = tmp_path / "newer.db"
    Store(newer).close()
    _sql(newer, f"UPDATE {store_mod.MARKER} SET value = '99'")
    with pytest.raises(ArenaError, match="schema version 99, newer than"):
        Store(newer)


def test_a_store_written_before_the_marker_is_adopted(played, tmp_path):
    db = _copy(played, tmp_path)
    _sql(db, f"DROP TABLE {store_mod.MARKER}")
    assert run_tournament(played[1], str(db), workers=1, progress=False)["cells_played"] == 0
    assert _sql(db, f"SELECT value FROM {store_mod.MARKER}") == [(str(store_mod.SCHEMA_VERSION),)]


def test_a_read_only_store_is_read_and_refuses_to_play_before_any_cell(played, tmp_path, monkeypatch):
    db = _copy(played, tmp_path)
    before = db.read_bytes()
    ro = Store(db, readonly=True)
    assert not ro.writable and len(ro.episodes("trust")) > 0
    with pytest.raises(ArenaError, match="read-only"):
        ro.claim("trust", "k", "run")
    ro.close()
    monkeypatch.setattr(store_mod, "_can_write", lambda path: False)  # as a non-root user's chmod 444 would
    _, t = played
    assert run_tournament(t, str(db), workers=1, progress=False)["cells_played"] == 0  # complete: reading is enough
    bigger = dataclasses.replace(t, episodes=3)
    with pytest.raises(ArenaError, match=r"read-only and \d+ of the \d+ cells of tournament 'trust' are missing"):
        run_tournament(bigger, str(db), workers=1, progress=False)
    assert db.read_bytes() == before


def test_two_tournaments_on_one_store_share_the_cells_and_play_each_once(played, tmp_path):
    """Run A (here) writes its first cell, then starts run B (a child) and waits until B has claimed a cell
    before going on: both runs must play cells, and between them each cell once."""
    cfg = tmp_path / "t.toml"
    cfg.write_text(CONFIG.replace("episodes = 2", "episodes = 4").replace('"uniform"]', '"uniform", "fgsm-action"]')
                   .replace("eps = [0.3]", "eps = [0.3, 1.0]"))
    db = tmp_path / "shared.db"
    t = parse(tomllib.loads(cfg.read_text()))
    cmd = [sys.executable, "-m", "osrl_arena.cli", "tournament", str(cfg), "--db", str(db), "--workers", "1", "--no-progress"]
    other: list[subprocess.Popen] = []

    def start_b_once_a_has_written(key: str, rows: int) -> None:
        if other:
            return
        other.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        deadline = time.time() + 240
        # A holds no claim now (its one cell in flight is written): a claim in the store is B's.
        while not _sql(db, "SELECT COUNT(*) FROM claims")[0][0]:
            assert other[0].poll() is None and time.time() < deadline, other[0].communicate()
            time.sleep(0.05)

    summary = run_tournament(t, str(db), workers=1, progress=False, on_cell=start_b_once_a_has_written)
    out, err = other[0].communicate(timeout=600)
    assert other[0].returncode == 0, err
    played_by_b = int(err.split("played ")[1].split(" cells")[0])
    assert summary["cells_played"] >= 1 and played_by_b >= 1, (summary, err)
    assert summary["cells_played"] + played_by_b == len(t.cells), (summary, err)
    assert summary["cells_by_others"] == played_by_b  # A waited for B's cells rather than playing them
    cells = _sql(db, "SELECT cell, COUNT(*) FROM cells GROUP BY cell")
    assert len(cells) == len(t.cells) and all(n == 1 for _, n in cells), cells
    assert _sql(db, "SELECT COUNT(*) FROM episodes") == [(len(t.cells) * t.episodes,)]
    assert _sql(db, "SELECT COUNT(*) FROM claims") == [(0,)]


def test_a_dead_runs_claim_is_taken_over(played, tmp_path):
    db = tmp_path / "claims.db"
    _, t = played
    store = Store(db)
    cell = t.cells[0].key
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    _sql(db, "INSERT INTO claims VALUES (?, ?, 'dead-run', ?, ?, 0)", "trust", cell, store_mod.HOST, int(dead.stdout))
    assert not store.claimed("trust", cell)
    store.close()
    summary = run_tournament(t, str(db), workers=1, progress=False)
    assert summary["cells_played"] == len(t.cells)


def test_a_store_in_a_folder_that_cannot_be_written_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(store_mod, "_can_write", lambda path: False)
    with pytest.raises(ArenaError, match="cannot create results store .*: its folder is not writable"):
        Store(tmp_path / "new.db")
    assert not (tmp_path / "new.db").exists()


def test_a_victim_file_that_does_not_match_its_card_is_refused_before_any_row(tmp_path, monkeypatch):
    import json

    from osrl_arena.errors import ConfigError
    from osrl_arena.victims import policies_dir

    for ext in (".zip", ".json"):
        shutil.copyfile(policies_dir() / f"ddpg-invertedpendulum{ext}", tmp_path / f"ddpg-invertedpendulum{ext}")
    card = json.loads((tmp_path / "ddpg-invertedpendulum.json").read_text())
    card["sha256"] = "0" * 64
    (tmp_path / "ddpg-invertedpendulum.json").write_text(json.dumps(card))
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    data = tomllib.loads(CONFIG)
    data["block"][0]["shields"] = ["passthrough"]
    with pytest.raises(ConfigError, match="block\\[0\\].victims: .*sha256"):
        parse(data)
