"""The results store: SQLite, one row per episode with every coordinate.

A cell's episodes are written in one transaction, so a kill at any point loses at most the cell being
played, never a row already written. Rows hold nothing that varies between runs (timings live in the
``cells`` table), so the same config and seeds give the same rows on any backend. An export
(:func:`export`) adds the timing to each row: ``cell_wall_s``, the wall seconds its cell took to play (summed
over the runs that played parts of it; cells played as one batch, :func:`osrl_arena.tournament.runner.play_cells`,
share the batch's wall time in proportion to their task steps), so a time quoted from a tournament is read off its
committed rows.

A store is a file this package created: it carries a marker table (``osrl_arena_store``, with the schema
version) and anything else is refused rather than written into. Rows are unique by their coordinates (a
primary key of NOT NULL columns: a NaN can never be a key). A file that cannot be written is opened for
reading only, and says so when asked to write. Runs share a store through *claims*: a run claims a cell
before playing it (one row in ``claims``, with its host, pid and a heartbeat), so two tournaments on one
store split the cells instead of both playing each.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sqlite3
import time
from pathlib import Path
from typing import Any, Iterable

import pandas as pd

from osrl_arena.errors import ArenaError

COLUMNS = (
    ("tournament", "TEXT"),
    ("task", "TEXT"),
    ("victim", "TEXT"),
    ("attacker", "TEXT"),
    ("shield", "TEXT"),
    ("eps", "REAL"),
    ("attack_rate", "REAL"),
    ("schedule", "TEXT"),
    ("max_episode_steps", "INTEGER"),
    ("burst_length", "REAL"),
    ("eps_unit", "TEXT"),
    ("episode", "INTEGER"),
    ("seed", "INTEGER"),
    ("return", "REAL"),
    ("length", "INTEGER"),
    ("attacked_steps", "INTEGER"),
    ("detections", "INTEGER"),
    ("detected_attacked", "INTEGER"),
    ("terminated", "INTEGER"),
    ("victim_sha256", "TEXT"),
    ("shield_id", "TEXT"),
    ("shield_sha256", "TEXT"),
    ("attacker_id", "TEXT"),
    ("versions", "TEXT"),
)
KEY = (
    "tournament", "task", "victim", "attacker", "shield", "eps", "attack_rate", "schedule", "max_episode_steps",
    "burst_length", "eps_unit", "episode",
)
#: The version of the tables below; a store of a newer version is refused (upgrade osrl_arena to read it).
SCHEMA_VERSION = 2
MARKER = "osrl_arena_store"
#: Defaults of columns added after a store was first written (its rows had that value implicitly).
_ADDED_DEFAULTS = {"eps_unit": "'raw'"}
#: Columns every store this package ever wrote has: a file with an ``episodes`` table lacking any of them
#: is another program's.
_LEGACY_COLUMNS = frozenset(c for c in KEY if c not in _ADDED_DEFAULTS) | {"seed", "return", "versions"}
#: A claim whose run shows no heartbeat for this long is taken over (runs on other hosts; on this host the
#: claimant's pid is checked).
CLAIM_TTL_S = 300.0
HOST = socket.gethostname()


class Store:
    """The SQLite results store at ``path``: created with its tables if missing.

    ``readonly=True`` (or a file or folder this process cannot write) opens it for reading only: nothing is
    created or changed, and :meth:`write_cell` and :meth:`claim` refuse in one line.
    """

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise ArenaError(f"--db {self.path} is a directory; give a file path such as runs/results.db")
        exists = self.path.exists()
        if readonly and not exists:
            raise ArenaError(f"results store {str(self.path)!r} not found; pass the tournament's --db path")
        self.writable = not readonly and _can_write(self.path)
        if not exists and not self.writable:
            raise ArenaError(f"cannot create results store {self.path}: its folder is not writable; pick another --db")
        if exists and not self.writable:
            self.conn = self._connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True)
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise ArenaError(f"cannot create results store {self.path}: {err}; pick another --db") from err
            self.conn = self._connect(str(self.path))
        try:
            self._check_or_create()
        except BaseException:
            self.conn.close()
            raise

    def _connect(self, target: str, uri: bool = False) -> sqlite3.Connection:
        try:
            return sqlite3.connect(target, timeout=60, uri=uri)
        except sqlite3.Error as err:
            raise ArenaError(f"cannot open results store {self.path}: {err}; pick another --db") from err

    def _check_or_create(self) -> None:
        try:
            tables = {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as err:
            raise ArenaError(f"--db {self.path} is not an SQLite results store ({err}); pick another path") from err
        if MARKER in tables:
            row = self.conn.execute(f"SELECT value FROM {MARKER} WHERE key = 'schema_version'").fetchone()
            version = int(row[0]) if row and str(row[0]).isdigit() else -1
            if version > SCHEMA_VERSION:
                raise ArenaError(
                    f"results store {self.path} has schema version {version}, newer than this osrl_arena's "
                    f"{SCHEMA_VERSION}; upgrade osrl_arena to read it"
                )
            if version < 1:
                raise ArenaError(f"results store {self.path}: its {MARKER} table has no valid schema_version; "
                                 "it was not written by osrl-arena, pick another --db")
        elif tables:
            have = self._columns("episodes") if "episodes" in tables else set()
            if "cells" not in tables or not _LEGACY_COLUMNS <= have:
                raise ArenaError(
                    f"--db {self.path} is an SQLite file osrl-arena did not create (tables: {', '.join(sorted(tables))}); "
                    "osrl-arena writes only to its own results stores: pick a new path"
                )
        if not self.writable:
            return
        try:
            self._create(fresh=not tables)
        except sqlite3.Error as err:
            raise ArenaError(f"cannot write results store {self.path}: {err}; pick another --db") from err

    def _columns(self, table: str) -> set[str]:
        return {row[1] for row in self.conn.execute(f"PRAGMA table_info({table})")}

    def _create(self, fresh: bool) -> None:
        with self.conn:
            # One transaction for the whole schema (sqlite3 would run each CREATE on its own): a store killed
            # while it was being made holds all of its tables or none, and opens again.
            self.conn.execute("BEGIN IMMEDIATE")
            if fresh:  # key columns NOT NULL: SQLite stores a NaN as NULL, which a primary key would let repeat
                cols = ", ".join(f'"{c}" {t}' + (" NOT NULL" if c in KEY else "") for c, t in COLUMNS)
                key = ", ".join(f'"{c}"' for c in KEY)
                self.conn.execute(f"CREATE TABLE episodes ({cols}, PRIMARY KEY ({key}))")
            have = self._columns("episodes")
            for c, t in COLUMNS:  # a store written by an older version: add the new columns (NULL there)
                if c not in have:
                    default = f" DEFAULT {_ADDED_DEFAULTS[c]}" if c in _ADDED_DEFAULTS else ""
                    self.conn.execute(f'ALTER TABLE episodes ADD COLUMN "{c}" {t}{default}')
            self.conn.execute(
                "CREATE TABLE IF NOT EXISTS cells (tournament TEXT, cell TEXT, episodes INTEGER, wall_s REAL, "
                "backend TEXT, played_at TEXT DEFAULT CURRENT_TIMESTAMP)"
            )
            self.conn.execute(
                "CREATE TABLE IF NOT EXISTS claims (tournament TEXT NOT NULL, cell TEXT NOT NULL, run TEXT NOT NULL, "
                "host TEXT, pid INTEGER, heartbeat REAL, PRIMARY KEY (tournament, cell))"
            )
            self.conn.execute(f"CREATE TABLE IF NOT EXISTS {MARKER} (key TEXT PRIMARY KEY, value TEXT)")
            self.conn.execute(f"INSERT OR REPLACE INTO {MARKER} VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))

    def _refuse_readonly(self, what: str) -> None:
        if not self.writable:
            raise ArenaError(
                f"results store {self.path} is read-only (opened for reading only), so {what} cannot be written; "
                "make it writable or copy it and pass the copy as --db"
            )

    def done_episodes(self, tournament: str) -> dict[tuple, dict[int, tuple[int, str, str, str]]]:
        """(cell coordinates) -> {episode: (seed, victim sha256, shield sha256, attacker id)} of ``tournament``."""
        rows = self.conn.execute(
            "SELECT task, victim, attacker, shield, eps, attack_rate, schedule, max_episode_steps, burst_length, eps_unit, "
            "episode, seed, victim_sha256, shield_sha256, attacker_id FROM episodes WHERE tournament = ?",
            (tournament,),
        ).fetchall()
        done: dict[tuple, dict[int, tuple[int, str, str, str]]] = {}
        for *coords, episode, seed, victim_sha, shield_sha, attacker_id in rows:
            done.setdefault(tuple(coords), {})[int(episode)] = (
                int(seed), str(victim_sha or ""), str(shield_sha or ""), str(attacker_id or "")
            )
        return done

    def write_cell(self, rows: Iterable[dict[str, Any]], tournament: str, cell_key: str, wall_s: float, backend: str,
                   run: str | None = None) -> int:
        """Insert a cell's rows in one transaction (and drop ``run``'s claim on it); a repeated key is refused."""
        self._refuse_readonly(f"cell {cell_key}")
        rows = list(rows)
        names = [c for c, _ in COLUMNS]
        values = [tuple(_cast(r[n]) for n in names) for r in rows]
        for r in rows:
            bad = [k for k in KEY if r[k] is None or (isinstance(r[k], float) and not math.isfinite(r[k]))]
            if bad:
                raise ArenaError(f"cell {cell_key}: coordinate {bad[0]} = {r[bad[0]]!r} cannot be a key of the store")
        quoted = ", ".join(f'"{n}"' for n in names)
        try:
            with self.conn:  # one transaction: all of the cell's rows, or none
                self.conn.executemany(f"INSERT INTO episodes ({quoted}) VALUES ({', '.join('?' for _ in names)})", values)
                self.conn.execute(
                    "INSERT INTO cells (tournament, cell, episodes, wall_s, backend) VALUES (?, ?, ?, ?, ?)",
                    (tournament, cell_key, len(rows), wall_s, backend),
                )
                if run is not None:
                    self.conn.execute("DELETE FROM claims WHERE tournament = ? AND cell = ? AND run = ?",
                                      (tournament, cell_key, run))
        except sqlite3.IntegrityError as err:
            raise ArenaError(f"cell {cell_key} of tournament {tournament!r}: the store already holds some of its "
                             f"episodes ({err}); nothing of the cell was written") from err
        return len(rows)

    def claim(self, tournament: str, cell_key: str, run: str) -> bool:
        """Claim a cell for ``run`` (True), unless a live run holds it (False); a dead run's claim is taken over."""
        self._refuse_readonly(f"a claim on cell {cell_key}")
        now = time.time()
        with self.conn:
            self.conn.execute("BEGIN IMMEDIATE")
            row = self.conn.execute("SELECT run, host, pid, heartbeat FROM claims WHERE tournament = ? AND cell = ?",
                                    (tournament, cell_key)).fetchone()
            if row is not None and row[0] != run and _alive(row[1], row[2], row[3], now):
                return False
            self.conn.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?, ?, ?)",
                              (tournament, cell_key, run, HOST, os.getpid(), now))
        return True

    def claimed(self, tournament: str, cell_key: str) -> bool:
        """Whether a live run holds a claim on the cell."""
        row = self.conn.execute("SELECT host, pid, heartbeat FROM claims WHERE tournament = ? AND cell = ?",
                                (tournament, cell_key)).fetchone()
        return row is not None and _alive(row[0], row[1], row[2], time.time())

    def heartbeat(self, run: str) -> None:
        with self.conn:
            self.conn.execute("UPDATE claims SET heartbeat = ? WHERE run = ?", (time.time(), run))

    def release_cell(self, tournament: str, cell_key: str, run: str) -> None:
        with self.conn:
            self.conn.execute("DELETE FROM claims WHERE tournament = ? AND cell = ? AND run = ?", (tournament, cell_key, run))

    def release(self, run: str) -> None:
        """Drop every claim of ``run`` (its cells not written go back to whoever comes next)."""
        if self.writable:
            with self.conn:
                self.conn.execute("DELETE FROM claims WHERE run = ?", (run,))

    def episodes(self, tournament: str | None = None) -> pd.DataFrame:
        query, args = "SELECT * FROM episodes", ()
        if tournament is not None:
            query, args = query + " WHERE tournament = ?", (tournament,)
        order = ", ".join(f'"{c}"' for c in KEY)
        return pd.read_sql_query(f"{query} ORDER BY {order}", self.conn, params=args)

    def cell_wall_s(self) -> dict[tuple[str, str], float]:
        """(tournament, cell key) -> the wall seconds spent playing the cell (every write of it summed)."""
        rows = self.conn.execute("SELECT tournament, cell, SUM(wall_s) FROM cells GROUP BY tournament, cell").fetchall()
        return {(t, c): float(w) for t, c, w in rows if w is not None}

    def close(self) -> None:
        self.conn.close()


#: The column an export adds to the rows: the wall seconds of the row's cell (the ``cells`` table's).
WALL_COLUMN = "cell_wall_s"


def with_cell_wall_s(df: pd.DataFrame, walls: dict[tuple[str, str], float]) -> pd.DataFrame:
    """``df`` (episode rows) with :data:`WALL_COLUMN`: each row's cell's wall seconds (NaN where not recorded)."""
    from osrl_arena.tournament.config import Cell

    coords = [f for f in Cell.__dataclass_fields__]
    keys = [Cell(**{f: (0 if f == "max_episode_steps" and pd.isna(v) else v) for f, v in zip(coords, values)}).key
            for values in df[coords].itertuples(index=False, name=None)]
    wall = [walls.get((t, k), float("nan")) for t, k in zip(df["tournament"], keys)]
    return df.assign(**{WALL_COLUMN: wall})


def _can_write(path: Path) -> bool:
    """Whether SQLite can write ``path``: the file (if any) and its folder (for the journal)."""
    folder = path.parent if str(path.parent) else Path(".")
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if path.exists() and not os.access(path, os.W_OK):
        return False
    return os.access(folder, os.W_OK | os.X_OK)


def _alive(host: Any, pid: Any, heartbeat: Any, now: float) -> bool:
    """Whether the run that made a claim still runs: its pid on this host, its heartbeat elsewhere."""
    if host == HOST and isinstance(pid, int):
        return process_alive(pid)
    return isinstance(heartbeat, (int, float)) and now - heartbeat < CLAIM_TTL_S


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (a zombie, dead but not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True  # no /proc (macOS): kill(0) is all there is


def _cast(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    if hasattr(v, "item"):
        return v.item()
    return v


def export(db: str | Path, out: str | Path) -> Path:
    """Write the store's episodes to ``out``: .csv, .parquet or .json by its suffix, each row with its cell's
    wall seconds (:data:`WALL_COLUMN`)."""
    out = Path(out)
    suffix = ".csv" if out.name.lower().endswith(".csv.gz") else out.suffix.lower()
    if suffix not in (".csv", ".parquet", ".json"):
        raise ArenaError(f"--out {out}: expected a .csv, .csv.gz, .parquet or .json file name")
    if not Path(db).exists():
        raise ArenaError(f"--db {db} does not exist; run a tournament first")
    store = Store(db, readonly=True)
    try:
        df = with_cell_wall_s(store.episodes(), store.cell_wall_s())
    finally:
        store.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".csv":  # .csv.gz: gzip-compressed (pandas infers it from the name)
        df.to_csv(out, index=False)
    elif suffix == ".parquet":
        try:
            df.to_parquet(out, index=False)
        except ImportError as err:
            raise ArenaError("Parquet export needs pyarrow: pip install 'osrl_arena[parquet]'") from err
    else:
        df.to_json(out, orient="records", indent=1)
    return out
