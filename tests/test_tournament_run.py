"""Tournaments: resumable after SIGKILL and SIGTERM, identical rows on the local and Ray backends, export."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pandas as pd
import pytest

from osrl_arena.tournament.config import parse
from osrl_arena.tournament.runner import run_tournament
from osrl_arena.tournament.store import Store, export

# Cheap cells: a random victim falls within a few dozen steps; still a real grid of attacker x shield.
CONFIG = textwrap.dedent("""
    name = "kill-test"
    episodes = 3
    seed = 7

    [[block]]
    task = "InvertedPendulum-v5"
    victims = ["ddpg-invertedpendulum"]
    attackers = ["none", "uniform", "fgsm-action"]
    shields = ["passthrough", "osrl-paper"]
    eps = [0.3, 1.5]
    attack_rates = [0.5, 1.0]
    max_episode_steps = 60
""")

ROW_COLUMNS = None  # every column: rows hold nothing that varies between runs


def _rows(db) -> pd.DataFrame:
    return Store(db).episodes().reset_index(drop=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    import tomllib

    db = tmp_path_factory.mktemp("ref") / "ref.db"
    t = parse(tomllib.loads(CONFIG))
    summary = run_tournament(t, str(db), workers=1, progress=False)
    assert summary["episodes"] == len(t.cells) * t.episodes
    return db, t


@pytest.mark.slow  # 35 s; tests/test_tournament_promises.py kills a smaller run at seeded random points
def test_sigkill_at_a_random_point_then_resume_gives_the_uninterrupted_rows(reference, tmp_path):
    ref_db, t = reference
    cfg = tmp_path / "t.toml"
    cfg.write_text(CONFIG)
    db = tmp_path / "killed.db"
    cmd = [sys.executable, "-m", "osrl_arena.cli", "tournament", str(cfg), "--db", str(db), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    # Kill once some but not all cells are in the store (a random point of the run).
    rng = np.random.default_rng(int(time.time()))
    target = int(rng.integers(1, len(t.cells) - 1))
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if db.exists():
            try:
                n = Store(db).conn.execute("SELECT COUNT(DISTINCT cell) FROM cells").fetchone()[0]
            except Exception:
                n = 0
            if n >= target:
                break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(_rows(db)) if db.exists() else 0
    assert partial < len(t.cells) * t.episodes, "the run finished before it could be killed"
    rerun = subprocess.run(cmd, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db))
    # And a third run plays nothing.
    again = run_tournament(t, str(db), workers=1, progress=False)
    assert again["cells_played"] == 0 and again["cells_skipped"] == len(t.cells)


def _group(pgid: int) -> list[int]:
    """Pids of the live processes in process group ``pgid`` (the parent, forkserver, tracker and workers)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z" and int(fields[2]) == pgid:
                pids.append(int(entry))
    return pids


def _gone(pgid: int, within_s: float) -> bool:
    deadline = time.time() + within_s
    while time.time() < deadline:
        if not _group(pgid):
            return True
        time.sleep(0.2)
    return False


def _started(db, proc) -> None:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        try:
            if Store(db, readonly=True).conn.execute("SELECT COUNT(*) FROM cells").fetchone()[0] >= 1:
                return
        except Exception:
            pass
        time.sleep(0.05)


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process groups from /proc")
# SIGTERM's variant (25 s) runs by name (-m slow; test_sigterm_stops_... below is its default-suite version);
# SIGKILL, the harder case (the workers must notice the parent's death on their own), stays in the default suite.
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGTERM, marks=pytest.mark.slow), signal.SIGKILL])
def test_the_parent_killed_alone_takes_its_workers_with_it(reference, tmp_path, sig):
    """SIGTERM is handled like Ctrl-C (exit 143, one line); after SIGKILL the workers notice within a second."""
    ref_db, t = reference
    cfg = tmp_path / "t.toml"
    cfg.write_text(CONFIG)
    db = tmp_path / "term.db"
    cmd = [sys.executable, "-m", "osrl_arena.cli", "tournament", str(cfg), "--db", str(db), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _started(db, proc)
    assert proc.poll() is None, "the run finished before it could be signalled"
    os.kill(proc.pid, sig)  # the parent only, as `kill PID` does
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGTERM:
        assert proc.returncode == 143 and err.strip().splitlines()[-1] == "osrl-arena tournament: terminated", err
    assert _gone(proc.pid, within_s=10), f"left running: {_group(proc.pid)}"
    assert "Traceback" not in err
    rerun = subprocess.run(cmd, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db))


#: A child running ``osrl-arena tournament`` (argv: the CLI's arguments) whose first cell, once written, blocks
#: the parent until a signal comes, so the signal always finds the run under way; it touches argv[0] + ".written".
BLOCK_AFTER_FIRST_CELL = textwrap.dedent("""
    import pathlib, sys, time
    from osrl_arena.cli import main
    from osrl_arena.tournament.store import Store

    marker, write = pathlib.Path(sys.argv[1] + ".written"), Store.write_cell

    def write_then_block(self, *args, **kwargs):
        n = write(self, *args, **kwargs)
        if not marker.exists():
            marker.touch()
            time.sleep(300)
        return n

    Store.write_cell = write_then_block
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process groups from /proc")
def test_sigterm_stops_a_tournament_as_ctrl_c_does_and_the_pool_resumes_it_to_the_serial_rows(tmp_path):
    """SIGTERM to the parent (as ``kill PID``) mid-run: exit 143 with one line, no traceback, no worker left,
    the cell written kept; the re-run on the local process pool gives the serial run's rows."""
    import tomllib

    small = (CONFIG.replace("episodes = 3", "episodes = 2").replace("eps = [0.3, 1.5]", "eps = [0.3]")
             .replace("attack_rates = [0.5, 1.0]", "attack_rates = [1.0]").replace("= 60", "= 20"))
    t = parse(tomllib.loads(small))
    assert len(t.cells) == 6
    ref_db = tmp_path / "serial.db"
    run_tournament(t, str(ref_db), workers=1, progress=False)
    cfg = tmp_path / "t.toml"
    cfg.write_text(small)
    db = tmp_path / "term.db"
    args = ["tournament", str(cfg), "--db", str(db), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-c", BLOCK_AFTER_FIRST_CELL, str(db), *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 240
    while not (tmp_path / "term.db.written").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1]
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "osrl-arena tournament: terminated", err
    assert "Traceback" not in err, err
    assert _gone(proc.pid, within_s=10), f"left running: {_group(proc.pid)}"
    assert len(_rows(db)) == t.episodes  # the one cell written before the signal
    summary = run_tournament(t, str(db), workers=2, progress=False)
    assert summary["cells_played"] == len(t.cells) - 1
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db))


@pytest.mark.slow  # 16 s (a local Ray instance): slow only; the process pool's rows are checked in the default suite
def test_ray_backend_gives_the_same_rows(reference, tmp_path):
    pytest.importorskip("ray")
    ref_db, t = reference
    db = tmp_path / "ray.db"
    run_tournament(t, str(db), backend="ray", workers=2, progress=False)
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db))


@pytest.mark.slow  # 11 s; test_sigterm_stops_... plays all but one cell on the same 2-worker pool and compares
def test_local_pool_gives_the_same_rows(reference, tmp_path):
    ref_db, t = reference
    db = tmp_path / "pool.db"
    run_tournament(t, str(db), workers=2, progress=False)
    pd.testing.assert_frame_equal(_rows(db), _rows(ref_db))


def test_rows_have_every_coordinate_and_export(reference, tmp_path):
    ref_db, t = reference
    df = _rows(ref_db)
    for col in ("task", "victim", "attacker", "shield", "eps", "attack_rate", "schedule", "episode", "seed", "return",
                "length", "attacked_steps", "detections", "victim_sha256", "shield_sha256", "versions"):
        assert col in df.columns and df[col].notna().all()
    assert (df.loc[df.attacker == "none", "attacked_steps"] == 0).all()
    for suffix in (".csv", ".parquet", ".json"):
        out = export(ref_db, tmp_path / f"rows{suffix}")
        assert out.stat().st_size > 0
    back = pd.read_csv(tmp_path / "rows.csv")
    assert len(back) == len(df)
    assert "eps_unit" in df.columns and set(df["eps_unit"]) == {"raw"}
    from osrl_arena.leaderboard.io import load_episodes

    again = load_episodes(tmp_path / "rows.csv")  # the committed results files beside docs/ tables
    assert sorted(again["return"]) == sorted(load_episodes(ref_db)["return"])
    # The export adds one column: each row's cell's wall seconds, the store's cells table's figure.
    assert list(again.columns) == [*df.columns, "cell_wall_s"]
    walls = dict(Store(ref_db).conn.execute("SELECT cell, wall_s FROM cells").fetchall())
    assert len(walls) == len(t.cells) and all(w > 0 for w in walls.values())
    per_cell = again.groupby(["attacker", "shield", "eps", "attack_rate"])["cell_wall_s"]
    assert (per_cell.nunique() == 1).all()  # one figure a cell, on each of its rows
    assert sorted(per_cell.first()) == pytest.approx(sorted(walls.values()), rel=1e-12)
    import json

    rows = json.loads((tmp_path / "rows.json").read_text())
    assert all(r["cell_wall_s"] > 0 for r in rows)


def test_a_changed_seed_or_victim_never_reuses_the_old_rows(reference, tmp_path):
    """Re-running under the same name with another seed, or after the victim's file changed, stops in one line."""
    import dataclasses
    import shutil

    from osrl_arena.errors import ArenaError

    ref_db, t = reference
    db = tmp_path / "copy.db"
    shutil.copyfile(ref_db, db)
    assert run_tournament(t, str(db), workers=1, progress=False)["cells_played"] == 0  # same config: all there
    with pytest.raises(ArenaError, match="other seeds .* seed 700000, the config's is 800000"):
        run_tournament(dataclasses.replace(t, seed=8), str(db), workers=1, progress=False)
    con = __import__("sqlite3").connect(db)
    con.execute("UPDATE episodes SET victim_sha256 = 'f00d' WHERE episode = 0")
    con.commit()
    con.close()
    with pytest.raises(ArenaError, match="were played by victim ddpg-invertedpendulum with sha256 f00d"):
        run_tournament(t, str(db), workers=1, progress=False)
