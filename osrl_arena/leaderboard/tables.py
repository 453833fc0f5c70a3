"""Leaderboard tables: built once from episode rows, rendered as text (here), Markdown and HTML (report).

:func:`build_leaderboard` computes everything (matrices, intervals, rankings, game, ladder);
:func:`leaderboard_tables` turns it into :class:`Table` objects of formatted cells, which every renderer
shares, so the terminal, the Markdown and the HTML show the same numbers.
"""

from __future__ import annotations


import difflib
import re
import textwrap
from collections.abc import Callable, Collection
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import pandas as pd

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard import metrics as M
from osrl_arena.leaderboard.names import abbreviate

WIDTH = 100
LADDER_LABEL = "mixes attackers and shields on one scale"


@dataclass(frozen=True)
class Game:
    """The solved zero-sum game of one (task, eps); ``dropped`` attackers lacked some pairing."""

    value: float
    attacker_mix: pd.Series
    shield_mix: pd.Series
    dropped: tuple[str, ...]


@dataclass(frozen=True)
class Section:
    """Everything shown for one (task, eps)."""

    task: str
    eps: float
    by: str  # "shield" or "defender"
    value: str  # "norm_return", or "return" where nothing could be normalised
    matrix: pd.DataFrame  # (n_attackers, n_shields) means
    intervals: pd.DataFrame  # one row per cell: row, col, n, mean, mean_lo, mean_hi, iqm, iqm_lo, iqm_hi
    worst: pd.DataFrame  # metrics.worst_case
    game: Game | None
    damage: pd.DataFrame  # metrics.attacker_damage
    notes: tuple[str, ...]
    eps_unit: str = "raw"  # the unit of eps (osrl_arena.env.threat.resolve_eps)
    #: (n_attackers, n_diagnostics) means of the diagnostic columns (metrics.is_diagnostic), kept out of
    #: ``matrix`` and so out of every ranking, the game and the frontier.
    diagnostics: pd.DataFrame = field(default_factory=pd.DataFrame)


@dataclass(frozen=True)
class Leaderboard:
    sections: tuple[Section, ...]
    ladder: pd.DataFrame  # metrics.openskill_ratings
    conf: float
    reps: int
    method: str
    notes: tuple[str, ...]


@dataclass(frozen=True)
class Table:
    """A titled table of formatted cells; the first column is a label, the rest numbers or names."""

    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


def _num(x: float) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x:.2f}" if abs(x) < 100 else f"{x:.0f}"


def _ci(lo: float, hi: float) -> str:
    return f"[{_num(lo)}, {_num(hi)}]"


def _eps(e: float) -> str:
    return f"{e:g}"


def _list(values) -> str:
    vals = sorted(set(values))
    return ", ".join(_eps(v) if isinstance(v, (float, np.floating)) else str(v) for v in vals)


# ----------------------------------------------------------------------------------------------------------
# Building


def build_leaderboard(
    df: pd.DataFrame,
    task: str | None = None,
    *,
    by: Literal["auto", "shield", "defender"] = "auto",
    rng: M.SeedLike = 0,
    reps: int = 2000,
    conf: float = 0.95,
    method: Literal["percentile", "BCa", "basic"] = "percentile",
) -> Leaderboard:
    """Compute the leaderboard of episode rows, one :class:`Section` per (task, eps).

    Args:
        df: episode rows (``norm_return`` computed if absent).
        task: only this task; default all.
        by: matrix columns; ``"auto"`` uses shields where a task has one victim and ``victim+shield``
            defenders where it has several (so different victims are never averaged silently).
        rng: seed or Generator for the bootstrap and the ladder's match order.
        reps, conf, method: bootstrap settings (see :func:`metrics.interval_estimates`).
    """
    if df.empty:
        raise ArenaError("no episode rows to rank: run a tournament first")
    if "norm_return" not in df.columns:
        df = M.normalised_returns(df)
    if task is not None:
        tasks = sorted(set(df["task"]))
        if task not in tasks:
            close = difflib.get_close_matches(task, tasks, n=3, cutoff=0.4)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ArenaError(f"task {task!r} has no episodes in this store: it has {', '.join(tasks)}.{hint}")
        df = df[df["task"] == task]
    units = _units_by_task(df)
    gen = np.random.default_rng(rng)
    notes = []
    raw = df.loc[~df["normalised"], ["task", "victim"]].drop_duplicates()
    if not raw.empty:
        pairs = ", ".join(f"{t}/{v}" for t, v in raw.itertuples(index=False))
        notes.append(f"RAW returns (no clean passthrough episodes to normalise by) for {pairs}.")
    sections = []
    attacked = df[~M.no_attack_mask(df)]
    for (t, e), rows in attacked.groupby(["task", "eps"], sort=True):
        tb = by
        if by == "auto":
            tb = "shield" if df.loc[df["task"] == t, "victim"].nunique() == 1 else "defender"
        sections.append(
            replace(_section(df, str(t), float(e), tb, rows, gen, reps, conf, method), eps_unit=units.get(str(t), "raw"))
        )
    if not sections:
        raise ArenaError("no attack episodes to rank (only attacker 'none' or attack_rate 0): run attacks first")
    ladder_by = by
    if by == "auto":
        ladder_by = "shield" if df.groupby("task")["victim"].nunique().max() == 1 else "defender"
    ladder = M.openskill_ratings(df[~df["shield"].map(M.is_diagnostic).astype(bool)], rng=gen, by=ladder_by)
    return Leaderboard(tuple(sections), ladder, conf, reps, method, tuple(notes))


def _section(df, task, eps, by, attacked, gen, reps, conf, method) -> Section:
    value = "norm_return"
    cells = M.cell_rows(df, task, eps, by=by)
    A = M.matrix(df, task, eps, value=value, by=by)
    diag = [c for c in A.columns if M.is_diagnostic(c)]
    D, A = A[diag], A.drop(columns=diag)
    stats_rows = []
    for (r, c), grp in cells.groupby(["row", "col"], sort=False):
        est = M.interval_estimates(grp[value].to_numpy(), gen, reps=reps, conf=conf, method=method)
        stats_rows.append((r, c, len(grp), *est["mean"], *est["iqm"]))
    iv = pd.DataFrame(stats_rows, columns=["row", "col", "n", "mean", "mean_lo", "mean_hi", "iqm", "iqm_lo", "iqm_hi"])
    order = {a: i for i, a in enumerate(A.index)}, {s: i for i, s in enumerate(A.columns)}
    iv = iv.sort_values(["row", "col"], key=lambda s: s.map(order[0] if s.name == "row" else order[1])).reset_index(drop=True)

    complete = A.dropna(axis=0, how="any")
    game = None
    if not complete.empty:
        v, x, y = M.solve_zero_sum(complete)
        game = Game(v, x, y, tuple(a for a in A.index if a not in complete.index))

    notes = [
        ("Columns are defenders, victim+shield ('ddpg' = ddpg with no shield). Pooled over"
         if by == "defender" else f"Pooled over victims {_list(cells['victim'])};")
        + f" attack rates {_list(attacked['attack_rate'])}; schedules {_list(attacked['schedule'])}; "
        "every episode weighs the same.",
        "Value: normalised return, 1 = the unattacked victim without a shield. Row 'none' = the no-attack "
        "episodes (any eps): an attacker may always choose not to attack.",
    ]
    if not cells["normalised"].all():
        notes.append("Some cells hold RAW returns (no clean episodes to normalise by); compare them with care.")
    if game is not None and game.dropped:
        notes.append(f"Game leaves out attackers that did not meet every column: {', '.join(game.dropped)}.")
    if diag:
        notes.append(f"Diagnostics, not defences (they read the arena's attacked flag): {', '.join(diag)}; shown in "
                     "their own table, never ranked, not in the game.")
    return Section(task, eps, by, value, A, iv, M.worst_case(A), game, M.attacker_damage(A), tuple(notes),
                   diagnostics=D)


# ----------------------------------------------------------------------------------------------------------
# Tables


def summary_frame(s: Section) -> pd.DataFrame:
    """The answer of one (task, eps), one row per column of its matrix (shield or defender id), best worst case
    first: ``clean``, ``clean_lo``, ``clean_hi``, ``clean_n`` (the ``"none"`` row's cell: mean, CI, episodes;
    NaN / 0 without one), ``worst``, ``worst_lo``, ``worst_hi``, ``worst_n``, ``attacker`` (the worst case's,
    :func:`metrics.worst_case`), ``frontier`` (bool, :func:`metrics.frontier`) and ``weight`` (its weight in the
    game's equilibrium mixture, NaN without a game)."""
    iv = s.intervals.set_index(["row", "col"])
    on_front = M.frontier(s.matrix)["frontier"] if M.NO_ATTACKER in s.matrix.index else pd.Series(dtype=bool)
    mix = s.game.shield_mix if s.game is not None else pd.Series(dtype=float)

    def cell(row: str, col: str) -> tuple[float, float, float, int]:
        if (row, col) not in iv.index:
            return np.nan, np.nan, np.nan, 0
        r = iv.loc[(row, col)]
        return float(r["mean"]), float(r["mean_lo"]), float(r["mean_hi"]), int(r["n"])

    rows = [(col, *cell(M.NO_ATTACKER, col), *cell(r.attacker, col)[1:], r.attacker, bool(on_front.get(col, False)),
             float(mix.get(col, np.nan)), r.worst)
            for col, r in s.worst.iterrows()]
    out = pd.DataFrame(rows, columns=[s.by, "clean", "clean_lo", "clean_hi", "clean_n", "worst_lo", "worst_hi",
                                      "worst_n", "attacker", "frontier", "weight", "worst"]).set_index(s.by)
    return out[["clean", "clean_lo", "clean_hi", "clean_n", "worst", "worst_lo", "worst_hi", "worst_n", "attacker",
                "frontier", "weight"]]


FAILED_ORACLE_MARK = "\u2020"  # dagger


def summary_table(
    s: Section, conf: float = 0.95, name: Callable[[str], str] = str, failed_oracles: Collection[str] = ()
) -> Table:
    """The summary of one (task, eps): each defender's clean return and worst case with their CIs, the attacker
    of the worst case, frontier membership and equilibrium weight; the game's value and the attackers'
    equilibrium mixture in the title. ``name`` shows a player id; the worst case of a column in
    ``failed_oracles`` (a defender whose own learned best responses all failed as oracles: none beat the fixed
    attacks against it, :mod:`osrl_arena.leaderboard.oracles`) is marked with a dagger."""
    pct = f"{conf:.0%}"
    f = summary_frame(s)
    title = section_title(s)
    if s.game is not None:
        att = s.game.attacker_mix.sort_values(ascending=False, kind="stable")
        title += (f": game value {_num(s.game.value)}; attackers' equilibrium mixture "
                  + ", ".join(f"{name(str(a))} {_num(w)}" for a, w in att.items() if w > 0))
    return Table(
        title,
        ("rank", s.by, "clean", f"{pct} CI", "worst case", f"{pct} CI", "worst attacker", "n", "frontier", "eq. weight"),
        tuple(
            (str(i), name(str(col)), _num(r.clean), _ci(r.clean_lo, r.clean_hi), _num(r.worst), _ci(r.worst_lo, r.worst_hi),
             name(r.attacker) + (f" {FAILED_ORACLE_MARK}" if str(col) in failed_oracles else ""), str(r.worst_n),
             "yes" if r.frontier else "", _num(r.weight))
            for i, (col, r) in enumerate(f.iterrows(), 1)
        ),
    )


def section_tables(
    s: Section, conf: float = 0.95, reps: int = 2000, method: str = "percentile", name: Callable[[str], str] = str
) -> list[Table]:
    """The formatted tables of one section: matrix, intervals, shields, game, attackers; ``name`` shows a
    player id (the full id by default)."""
    pct = f"{conf:.0%}"
    col_name = s.by
    tables = [
        Table(
            "Mean normalised return, attacker x " + col_name,
            (f"attacker \\ {col_name}", *(name(str(c)) for c in s.matrix.columns)),
            tuple((name(str(a)), *(_num(v) for v in row)) for a, row in zip(s.matrix.index, s.matrix.to_numpy())),
        ),
        Table(
            f"Per cell: mean and IQM with {pct} CIs ({method} bootstrap, {reps} resamples)",
            ("attacker", col_name, "n", "mean", f"{pct} CI", "IQM", f"{pct} CI"),
            tuple(
                (name(str(r.row)), name(str(r.col)), str(r.n), _num(r.mean), _ci(r.mean_lo, r.mean_hi), _num(r.iqm), _ci(r.iqm_lo, r.iqm_hi))
                for r in s.intervals.itertuples(index=False)
            ),
        ),
    ]
    if not s.diagnostics.empty:
        tables.append(
            Table(
                f"Diagnostics, not defences: mean normalised return, attacker x {col_name} (an oracle reads the "
                "arena's attacked flag; it bounds what a shield can do and is never ranked)",
                (f"attacker \\ {col_name}", *(name(str(c)) for c in s.diagnostics.columns)),
                tuple((name(str(a)), *(_num(v) for v in row))
                      for a, row in zip(s.diagnostics.index, s.diagnostics.to_numpy())),
            )
        )
    mix = s.game.shield_mix if s.game is not None else pd.Series(dtype=float)
    front = M.frontier(s.matrix) if M.NO_ATTACKER in s.matrix.index else None
    clean = front["clean"] if front is not None else pd.Series(dtype=float)
    on_front = front["frontier"] if front is not None else pd.Series(dtype=bool)
    tables.append(
        Table(
            f"{col_name.capitalize()}s ranked by worst case (lowest mean over attackers); frontier: no other "
            f"{col_name} is as good both clean and in the worst case",
            ("rank", col_name, "worst", "worst attacker", "attackers", "clean", "frontier", "eq. weight"),
            tuple(
                (str(i), name(str(col)), _num(r.worst), name(r.attacker), str(r.attackers), _num(clean.get(col, np.nan)),
                 "yes" if on_front.get(col, False) else "", _num(mix.get(col, np.nan)))
                for i, (col, r) in enumerate(s.worst.iterrows(), 1)
            ),
        )
    )
    if s.game is not None:
        g = s.game
        rows = [("shield" if col_name == "shield" else "defender", name(str(k)), _num(w)) for k, w in g.shield_mix.sort_values(ascending=False, kind="stable").items()]
        rows += [("attacker", name(str(k)), _num(w)) for k, w in g.attacker_mix.sort_values(ascending=False, kind="stable").items()]
        tables.append(
            Table(
                f"Zero-sum game, exact LP: value {_num(g.value)} ({col_name} maximises, attacker minimises the "
                "mean normalised return); equilibrium mixtures, ranked by weight",
                ("side", "strategy", "weight"),
                tuple(rows),
            )
        )
    tables.append(
        Table(
            f"Attackers ranked by damage (mean of 1 - normalised return over {col_name}s)",
            ("rank", "attacker", "damage", f"{col_name}s"),
            tuple((str(i), name(str(a)), _num(r.damage), str(int(r.shields))) for i, (a, r) in enumerate(s.damage.iterrows(), 1)),
        )
    )
    return tables


def ladder_table(ladder: pd.DataFrame, name: Callable[[str], str] = str) -> Table:
    other = next((r for r in ladder["role"] if r != "attacker"), "shield")
    return Table(
        f"OpenSkill ladder (Plackett-Luce), {LADDER_LABEL}: each attack episode is a match, the {other} wins "
        "if its normalised return > 0.5; ordinal = mu - 3 sigma",
        ("rank", "player", "role", "ordinal", "mu", "sigma", "matches", "wins"),
        tuple(
            (str(i), name(str(r.player)), r.role, _num(r.ordinal), _num(r.mu), _num(r.sigma), str(r.matches), str(r.wins))
            for i, r in zip(ladder.index, ladder.itertuples(index=False))
        ),
    )


def section_title(s: Section) -> str:
    unit = "" if s.eps_unit == "raw" else f" ({s.eps_unit} units)"
    return f"{s.task}, eps = {_eps(s.eps)}{unit}"


def _units_by_task(df: pd.DataFrame) -> dict[str, str]:
    """The eps unit of each task's rows; a task whose rows mix units cannot be ranked as one game."""
    if "eps_unit" not in df.columns:
        return {}
    units = df["eps_unit"].fillna("raw")
    out = {}
    for task, u in units.groupby(df["task"]):
        kinds = sorted(set(u))
        if len(kinds) > 1:
            raise ArenaError(
                f"task {task}: the store's rows mix eps units {', '.join(kinds)}, which are different budgets; "
                "rank them separately (one tournament per unit, or filter the rows by eps_unit)"
            )
        out[str(task)] = kinds[0]
    return out


# ----------------------------------------------------------------------------------------------------------
# Text


_NUMERIC = re.compile(r"-|-?[0-9.]+|\[-?[0-9.]+, -?[0-9.]+\]|\[-, -\]")


def numeric_columns(t: Table) -> list[bool]:
    """Which columns of ``t`` hold only numbers (or intervals, or "-"): right-aligned by renderers."""
    return [bool(t.rows) and all(_NUMERIC.fullmatch(r[j]) for r in t.rows) for j in range(len(t.header))]


def _clip(text: str, n: int = 36) -> str:
    # The middle goes (names.abbreviate): a defender's victim family and its shield both stay readable.
    return abbreviate(text, n)


def text_table(t: Table, width: int = WIDTH) -> list[str]:
    """Render a table in at most ``width`` columns; columns that do not fit go on to a further block."""
    header = [_clip(h) for h in t.header]
    rows = [[_clip(c) for c in r] for r in t.rows]
    widths = [max(len(header[j]), *(len(r[j]) for r in rows)) if rows else len(header[j]) for j in range(len(header))]
    blocks, cur, used = [], [], widths[0]
    for j in range(1, len(header)):
        if cur and used + 2 + widths[j] > width:
            blocks.append(cur)
            cur, used = [], widths[0]
        cur.append(j)
        used += 2 + widths[j]
    blocks.append(cur)

    numeric = numeric_columns(t)

    def line(cells, cols):
        parts = [cells[0].ljust(widths[0])]
        parts += [cells[j].rjust(widths[j]) if numeric[j] else cells[j].ljust(widths[j]) for j in cols]
        return "  ".join(parts).rstrip()

    out = textwrap.wrap(t.title, width)
    for b, cols in enumerate(blocks):
        if b:
            out.append("")
        out.append(line(header, cols))
        out.append("  ".join(["-" * widths[0]] + ["-" * widths[j] for j in cols]))
        out.extend(line(r, cols) for r in rows)
    return out


def leaderboard_text(
    df: pd.DataFrame,
    task: str | None = None,
    *,
    by: Literal["auto", "shield", "defender"] = "auto",
    rng: M.SeedLike = 0,
    reps: int = 2000,
    conf: float = 0.95,
    width: int = WIDTH,
) -> str:
    """The leaderboard as plain text, at most ``width`` (100) columns wide.

    For each (task, eps): the attacker x shield matrix of mean normalised return; each cell's mean and IQM
    with bootstrap CIs; shields ranked by worst case with their equilibrium weights; the zero-sum game's
    value and mixtures; attackers ranked by damage. Then the openskill ladder, labelled as mixing the roles.
    """
    return render_text(build_leaderboard(df, task, by=by, rng=rng, reps=reps, conf=conf), width)


def render_text(board: Leaderboard, width: int = WIDTH) -> str:
    """Render a built :class:`Leaderboard` as text (see :func:`leaderboard_text`)."""
    out: list[str] = []
    for note in board.notes:
        out += textwrap.wrap("NOTE: " + note, width)
    for s in board.sections:
        title = f" {section_title(s)} "
        out += ["", title.center(width, "=")]
        for note in s.notes:
            out += textwrap.wrap(note, width)
        for t in section_tables(s, board.conf, board.reps, board.method):
            out += [""] + text_table(t, width)
    out += ["", f" Ladder: {LADDER_LABEL} ".center(width, "=")]
    out += text_table(ladder_table(board.ladder), width)
    return "\n".join(out).lstrip("\n") + "\n"
