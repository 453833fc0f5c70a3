"""The store's promise "killed at any point, every cell written is kept and a re-run plays only what is missing",
in the default suite, on a tiny tournament: SIGKILL at seeded random SQL statements of a run (one inside a cell's
write transaction) and at every statement of the store's creation.

SIGTERM mid-run and the local pool's rows are in ``test_tournament_run.py`` (``test_sigterm_stops_...``), two
runs sharing a store in ``test_store_trust.py``; the slow variants there play a larger grid (and Ray's rows,
which need a local Ray instance, are slow only).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import tomllib

import numpy as np
import pandas as pd
import pytest

from osrl_arena.tournament import store as store_mod
from osrl_arena.tournament.config import parse
from osrl_arena.tournament.runner import run_tournament
from osrl_arena.tournament.store import Store

CONFIG = textwrap.dedent("""
    name = "promises"
    episodes = 2
    seed = 11

    [[block]]
    task = "InvertedPendulum-v5"
    victims = ["ddpg-invertedpendulum"]
    attackers = ["none", "uniform", "fgsm-action"]
    shields = ["passthrough", "osrl-paper"]
    eps = [0.3]
    attack_rates = [1.0]
    max_episode_steps = 20
""")

#: Run in a child process: the tournament of argv[1] into argv[2], SIGKILLed by itself just before the SQL
#: statement number argv[3] of its main connections to the store (0: never); prints the statements it ran.
KILLER = textwrap.dedent("""
    import json, os, signal, sys, threading, tomllib
    from osrl_arena.tournament import store as store_mod
    from osrl_arena.tournament.config import parse
    from osrl_arena.tournament.runner import run_tournament

    kill_at, seen = int(sys.argv[3]), []
    connect = store_mod.Store._connect

    def traced(self, target, uri=False):
        conn = connect(self, target, uri)
        if threading.current_thread() is threading.main_thread():  # not the heartbeat's (timed) connection
            def trace(sql):
                seen.append(sql)
                if len(seen) == kill_at:
                    os.kill(os.getpid(), signal.SIGKILL)
            conn.set_trace_callback(trace)
        return conn

    store_mod.Store._connect = traced
    run_tournament(parse(tomllib.loads(open(sys.argv[1]).read())), sys.argv[2], workers=1, progress=False)
    print(json.dumps(seen))
""")


def _rows(db) -> pd.DataFrame:
    store = Store(db, readonly=True)
    try:
        return store.episodes().reset_index(drop=True)
    finally:
        store.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("promises")
    cfg = folder / "t.toml"
    cfg.write_text(CONFIG)
    t = parse(tomllib.loads(CONFIG))
    db = folder / "ref.db"
    summary = run_tournament(t, str(db), workers=1, progress=False)
    assert summary["cells_played"] == len(t.cells) == 6
    return cfg, t, db


def _child(script: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def _writes(sql: list[str]) -> list[tuple[int, int]]:
    """(BEGIN, COMMIT) statement indices (0-based) of each cell's write transaction."""
    out = []
    for i, stmt in enumerate(sql[:-1]):
        if stmt.strip() == "BEGIN" and sql[i + 1].startswith("INSERT INTO episodes"):
            out.append((i, next(j for j in range(i, len(sql)) if sql[j].strip() == "COMMIT")))
    return out


def _kill_and_resume(tiny, db, kill_at: int, written_cells: int, where: str) -> None:
    """SIGKILL a run of the tiny tournament before its statement ``kill_at`` (1-based); check that exactly the
    ``written_cells`` committed before survive, whole and as the uninterrupted run's; re-run; compare."""
    cfg, t, ref_db = tiny
    killed = _child(KILLER, str(cfg), str(db), str(kill_at))
    _, err = killed.communicate(timeout=300)
    assert killed.returncode == -signal.SIGKILL, f"{where}: {err}"
    written = _rows(db) if db.exists() else pd.DataFrame()
    assert len(written) == written_cells * t.episodes, f"{where}: {len(written)} rows survived"
    if len(written):
        cells = written.groupby(["attacker", "shield"]).size()
        assert (cells == t.episodes).all(), f"{where}: half a cell in the store: {cells.to_dict()}"
        assert (written.merge(_rows(ref_db), how="left", indicator=True)["_merge"] == "both").all(), where
    summary = run_tournament(t, str(db), workers=1, progress=False)
    assert summary["cells_played"] == len(t.cells) - written_cells, where
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db), obj=where)


def _statements(t, db, monkeypatch) -> list[str]:
    """The SQL statements a serial run of ``t`` sends on its main connections, as the child counts them."""
    seen: list[str] = []
    connect = Store._connect

    def traced(self, target, uri=False):
        conn = connect(self, target, uri)
        if threading.current_thread() is threading.main_thread():
            conn.set_trace_callback(seen.append)
        return conn

    monkeypatch.setattr(Store, "_connect", traced)
    run_tournament(t, str(db), workers=1, progress=False)
    monkeypatch.undo()
    return seen


def test_a_sigkill_at_a_random_point_keeps_the_cells_written_and_the_rerun_gives_the_same_rows(tiny, tmp_path,
                                                                                              monkeypatch):
    """Two seeded random points: one anywhere in the run, one inside a cell's write transaction (an INSERT
    done, its COMMIT not), where SQLite must roll that cell back on the next open."""
    _, t, _ = tiny
    sql = _statements(t, tmp_path / "count.db", monkeypatch)  # the same run's statements, never killed
    writes = _writes(sql)
    assert len(writes) == len(t.cells), sql
    seed = int(os.environ.get("OSRL_ARENA_KILL_SEED", "20261218"))
    rng = np.random.default_rng(seed)
    # Killed before statement k (1-based), statements 0 .. k-2 (0-based) have run.
    anywhere = int(rng.integers(1, len(sql) + 1))
    begin, commit = writes[int(rng.integers(len(writes)))]
    inside = int(rng.integers(begin + 3, commit + 2))  # the first INSERT (begin + 1) run, the COMMIT not
    for name, kill_at in (("anywhere", anywhere), ("inside a write", inside)):
        where = f"killed before statement {kill_at} of {len(sql)} ({name}; OSRL_ARENA_KILL_SEED={seed})"
        committed = sum(c <= kill_at - 2 for _, c in writes)
        _kill_and_resume(tiny, tmp_path / f"{name}.db", kill_at, committed, where)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="kills a forked child at each statement")
def test_a_store_killed_while_it_is_created_opens_again_at_every_statement(tmp_path, monkeypatch):
    """A kill while the tables are being made (a tournament's first moment) must not leave a file the store
    then refuses as another program's: the schema is one transaction."""
    seen: list[str] = []
    connect = Store._connect

    def traced(self, target, uri=False):
        conn = connect(self, target, uri)
        conn.set_trace_callback(seen.append)
        return conn

    monkeypatch.setattr(Store, "_connect", traced)
    Store(tmp_path / "count.db").close()
    monkeypatch.undo()
    assert len(seen) >= 5, seen
    for kill_at in range(1, len(seen) + 1):
        db = tmp_path / f"k{kill_at}.db"
        pid = os.fork()
        if pid == 0:  # the child: make the store, SIGKILLed before its statement kill_at
            try:
                count = [0]

                def killer(sql, count=count):
                    count[0] += 1
                    if count[0] == kill_at:
                        os.kill(os.getpid(), signal.SIGKILL)

                def child_connect(self, target, uri=False):
                    conn = connect(self, target, uri)
                    conn.set_trace_callback(killer)
                    return conn

                Store._connect = child_connect
                Store(db).close()
            finally:
                os._exit(0)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, (kill_at, status)
        store = Store(db)  # opens, whatever the kill left
        try:
            assert store.done_episodes("promises") == {}
            tables = {r[0] for r in store.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            assert {"episodes", "cells", "claims", store_mod.MARKER} <= tables, (kill_at, seen[kill_at - 1], tables)
        finally:
            store.close()
