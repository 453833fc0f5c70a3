"""Reading episode rows from the results store.

All reading of the store is in :func:`load_episodes`, so that a change of store (format, table, schema)
changes this one function and nothing downstream; :func:`load_stores` joins several stores' rows.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.metrics import EPISODE_COLUMNS

TABLE = "episodes"


def load_episodes(db_path: str | Path) -> pd.DataFrame:
    """Load the episode rows of a results store.

    Args:
        db_path: a SQLite file with a table ``episodes`` holding the columns of
            :data:`osrl_arena.leaderboard.metrics.EPISODE_COLUMNS` (more are kept), or a ``.csv`` export of one
            (``osrl-arena export --out rows.csv`` or ``rows.csv.gz``: the results files committed in ``docs/data/``).

    Returns:
        DataFrame, one row per episode.

    Raises:
        ArenaError: with a one-line message if the file is missing or not SQLite, the table is missing or
            empty, or columns are missing.
    """
    path = Path(db_path)
    if not path.is_file():
        raise ArenaError(f"results store {str(path)!r} not found: expected a SQLite file; pass the tournament's --db path")
    if path.name.lower().endswith((".csv", ".csv.gz")):
        try:
            return _checked(pd.read_csv(path), path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
            raise ArenaError(f"{str(path)!r} is not a CSV export of a results store ({err})") from err
    try:
        # Open read-only by URI: a plain connect() would create an empty database at a mistyped path.
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as err:
        raise ArenaError(f"cannot open results store {str(path)!r}: {err}") from err
    try:
        try:
            found = con.execute("SELECT name FROM sqlite_master WHERE type IN ('table', 'view') AND name = ?", (TABLE,)).fetchone()
        except sqlite3.DatabaseError as err:
            raise ArenaError(f"{str(path)!r} is not a SQLite results store ({err}); pass the tournament's --db file") from err
        if found is None:
            raise ArenaError(f"results store {str(path)!r} has no table {TABLE!r}: has a tournament written to it yet?")
        df = pd.read_sql_query(f"SELECT * FROM {TABLE}", con)
    finally:
        con.close()
    return _checked(df, path)


#: What makes an episode the same episode in two stores (``eps_unit`` and ``max_episode_steps`` too where a store has them).
_EPISODE_KEY = ("task", "victim", "shield", "attacker", "eps", "attack_rate", "schedule", "seed")


def load_stores(db_paths: Sequence[str | Path]) -> pd.DataFrame:
    """The episode rows of several results stores (each as :func:`load_episodes` reads it), as one DataFrame.

    Raises:
        ArenaError: as :func:`load_episodes` does, or if one episode (the same task, victim, shield, attacker,
            eps, attack rate, schedule and seed) is in two of the stores, which would count it twice.
    """
    if not db_paths:
        raise ArenaError("no results store given: pass at least one --db")
    frames = [load_episodes(p).assign(_store=str(p)) for p in db_paths]
    df = pd.concat(frames, ignore_index=True)
    key = [*_EPISODE_KEY, *(c for c in ("eps_unit", "max_episode_steps") if c in df.columns)]
    twice = df[df.duplicated(key, keep=False)]
    if not twice.empty:
        first = twice.iloc[0]
        same = twice[key].astype(str).agg("|".join, axis=1)  # as strings, so that NaN matches NaN
        stores = sorted(set(twice.loc[same == same.iloc[0], "_store"]))
        where = f"in {' and '.join(repr(s) for s in stores)}" if len(stores) > 1 else f"twice in {stores[0]!r}"
        n = int(df.duplicated(key).sum())
        raise ArenaError(f"{n} episode{'s are' if n > 1 else ' is'} in more than one store, e.g. {first['attacker']} against "
                         f"{first['victim']} + {first['shield']} at eps {first['eps']:g}, seed {first['seed']}, {where}: "
                         "pass each store once")
    return df.drop(columns="_store")


def _checked(df: pd.DataFrame, path: Path) -> pd.DataFrame:
    missing = [c for c in EPISODE_COLUMNS if c not in df.columns]
    if missing:
        raise ArenaError(f"table {TABLE!r} of {str(path)!r} lacks columns {', '.join(missing)}: expected {', '.join(EPISODE_COLUMNS)}")
    if df.empty:
        raise ArenaError(f"table {TABLE!r} of {str(path)!r} has no episodes yet: run a tournament first")
    for col in ("eps", "attack_rate", "return"):
        df[col] = df[col].astype(float)
    for col in ("task", "victim", "attacker", "shield", "schedule"):
        df[col] = df[col].astype(str)
    return df


def check_report_folder(out: str | Path) -> Path:
    """``out`` as a Path, or :class:`ArenaError` if it (or a folder above it, or its ``figures/``) is a file:
    the report writes a folder, which ``mkdir`` cannot make there."""
    out = Path(out)
    hint = "report writes a folder (leaderboard.md, leaderboard.html, figures/); give a folder path"
    if out.exists() and not out.is_dir():
        raise ArenaError(f"--out {out} is a file; {hint}")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ArenaError(f"--out {out} is inside {parent}, which is a file, not a folder; {hint}")
            break
    figures = out / "figures"
    if figures.exists() and not figures.is_dir():
        raise ArenaError(f"--out {out} holds a file named figures, where the report puts its plots; {hint}")
    return out
