"""The results store: SQLite, one row per episode with every coordinate.

A cell's episodes are written in one transaction, so a kill at any point loses at most the cell being
played, never a row already written; :meth:`Store.missing` tells a resumed tournament what is left.
Rows hold nothing that varies between runs (timings live in the ``cells`` table), so the same config
and seeds give the same rows on any backend.
"""

from __future__ import annotations

import json
import sqlite3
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
#: Defaults of columns added after a store was first written (its rows had that value implicitly).
_ADDED_DEFAULTS = {"eps_unit": "'raw'"}


class Store:
    """An SQLite results store at ``path`` (created with its tables if missing)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.exists() and self.path.is_dir():
            raise ArenaError(f"--db {self.path} is a directory; give a file path such as runs/results.db")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.conn = sqlite3.connect(self.path, timeout=60)
            cols = ", ".join(f'"{c}" {t}' for c, t in COLUMNS)
            key = ", ".join(f'"{c}"' for c in KEY)
            self.conn.execute(f"CREATE TABLE IF NOT EXISTS episodes ({cols}, PRIMARY KEY ({key}))")
            have = {row[1] for row in self.conn.execute("PRAGMA table_info(episodes)")}
            for c, t in COLUMNS:  # a store written by an older version: add the new columns (NULL there)
                if c not in have:
                    default = f" DEFAULT {_ADDED_DEFAULTS[c]}" if c in _ADDED_DEFAULTS else ""
                    self.conn.execute(f'ALTER TABLE episodes ADD COLUMN "{c}" {t}{default}')
            self.conn.execute(
                "CREATE TABLE IF NOT EXISTS cells (tournament TEXT, cell TEXT, episodes INTEGER, wall_s REAL, "
                "backend TEXT, played_at TEXT DEFAULT CURRENT_TIMESTAMP)"
            )
            self.conn.commit()
        except sqlite3.DatabaseError as err:
            raise ArenaError(f"--db {self.path} is not an SQLite results store ({err}); pick another path") from err

    def done_episodes(self, tournament: str) -> dict[tuple, dict[int, tuple[int, str, str]]]:
        """(cell coordinates) -> {episode index: (seed, victim sha256, shield sha256)} stored for ``tournament``."""
        rows = self.conn.execute(
            "SELECT task, victim, attacker, shield, eps, attack_rate, schedule, max_episode_steps, burst_length, eps_unit, "
            "episode, seed, victim_sha256, shield_sha256 FROM episodes WHERE tournament = ?",
            (tournament,),
        ).fetchall()
        done: dict[tuple, dict[int, tuple[int, str, str]]] = {}
        for *coords, episode, seed, victim_sha, shield_sha in rows:
            done.setdefault(tuple(coords), {})[int(episode)] = (int(seed), str(victim_sha or ""), str(shield_sha or ""))
        return done

    def write_cell(self, rows: Iterable[dict[str, Any]], tournament: str, cell_key: str, wall_s: float, backend: str) -> int:
        rows = list(rows)
        names = [c for c, _ in COLUMNS]
        with self.conn:  # one transaction: all of the cell's rows, or none
            self.conn.executemany(
                f"INSERT OR REPLACE INTO episodes ({', '.join(f'{chr(34)}{n}{chr(34)}' for n in names)}) "
                f"VALUES ({', '.join('?' for _ in names)})",
                [tuple(_cast(r[n]) for n in names) for r in rows],
            )
            self.conn.execute(
                "INSERT INTO cells (tournament, cell, episodes, wall_s, backend) VALUES (?, ?, ?, ?, ?)",
                (tournament, cell_key, len(rows), wall_s, backend),
            )
        return len(rows)

    def episodes(self, tournament: str | None = None) -> pd.DataFrame:
        query, args = "SELECT * FROM episodes", ()
        if tournament is not None:
            query, args = query + " WHERE tournament = ?", (tournament,)
        order = ", ".join(f'"{c}"' for c in KEY)
        return pd.read_sql_query(f"{query} ORDER BY {order}", self.conn, params=args)

    def close(self) -> None:
        self.conn.close()


def _cast(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    if hasattr(v, "item"):
        return v.item()
    return v


def export(db: str | Path, out: str | Path) -> Path:
    """Write the store's episodes to ``out``: .csv, .parquet or .json by its suffix."""
    out = Path(out)
    if not Path(db).exists():
        raise ArenaError(f"--db {db} does not exist; run a tournament first")
    df = Store(db).episodes()
    suffix = ".csv" if out.name.lower().endswith(".csv.gz") else out.suffix.lower()
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".csv":  # .csv.gz: gzip-compressed (pandas infers it from the name)
        df.to_csv(out, index=False)
    elif suffix == ".parquet":
        try:
            df.to_parquet(out, index=False)
        except ImportError as err:
            raise ArenaError("Parquet export needs pyarrow: pip install 'osrl_arena[parquet]'") from err
    elif suffix == ".json":
        df.to_json(out, orient="records", indent=1)
    else:
        raise ArenaError(f"--out {out}: expected a .csv, .csv.gz, .parquet or .json file name")
    return out
