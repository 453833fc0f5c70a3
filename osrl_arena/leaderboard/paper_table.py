"""The OSRL paper's Table 1 as data, and our episodes in its layout.

Table 1 of the paper gives, per task, the mean return of three defenders under FGSM at three eps levels and
attack rates 0/25/50/75/100%:

- ``DDPG``: a plain DDPG victim (ours: a victim named ``ddpg-*`` behind the ``passthrough`` shield);
- ``SA-DDPG``: the SA-MDP-regularised victim of Zhang et al. (2020) (ours: ``sa-ddpg-*`` + ``passthrough``);
- ``OSRL``: the DDPG victim behind the OSRL shield (ours: ``ddpg-*`` + a shield named ``osrl-paper*``).

Where a task has no DDPG victim, its TD3-family victims stand in: ``td3-*`` for DDPG (and OSRL) and
``sa-td3-*`` for SA-DDPG (Ant-v5 here, where no DDPG run on this project's compute learned to walk). A
stand-in fills a column only for a task with no rows of the victim it stands in for.

:data:`PAPER` is the table transcribed as printed (the paper's "Pendulum" is InvertedPendulum-v5 here, see
:mod:`osrl_arena.env.tasks`; its "Rancher" is an OCR typo of Reacher). :func:`ours_table` maps episode rows
of a results store onto the same grid; :func:`markdown_table` renders both side by side, "ours (paper)".
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

from osrl_arena.leaderboard.metrics import NO_ATTACKER, NO_SHIELD

DEFENDERS = ("DDPG", "SA-DDPG", "OSRL")
ATTACK_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)
STATS = ("mean", "std", "n")
MISSING = "—"
# Rates and eps are stored as SQLite REALs; cells are matched on values rounded to this many decimals.
_DECIMALS = 6

# Table 1 as printed: per task, its three eps levels and one row per attack rate (0, 25, 50, 75, 100%) of
# nine returns: (DDPG, SA-DDPG, OSRL) at the first eps, then at the second, then at the third.
_PRINTED: dict[str, tuple[tuple[float, float, float], tuple[tuple[float, ...], ...]]] = {
    "InvertedPendulum-v5": (
        (0.3, 1.5, 5.0),
        (
            (1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000),
            (1000, 1000, 1000, 245.98, 1000, 700.25, 36.72, 24.14, 1000),
            (987.29, 1000, 1000, 79.05, 1000, 226.10, 11.67, 6.71, 1000),
            (738.09, 1000, 997.84, 33.07, 41.8, 997.84, 6.55, 4.51, 997.84),
            (325.47, 1000, 43.64, 15.41, 24.76, 43.64, 5.54, 4.02, 43.64),
        ),
    ),
    "Ant-v5": (
        (0.2, 1.0, 2.5),
        (
            (1771.33, 2084.60, 1771.33, 1771.33, 2084.60, 1771.33, 1771.33, 2084.60, 1771.33),
            (1029.94, 2134.82, 1444.07, 56.57, 1655.71, 1444.07, -47.21, 981.04, 1444.07),
            (637.32, 2064.38, 1207.89, -127.54, 1283.70, 1207.89, -120.86, 360.72, 1201.99),
            (381.20, 2036.21, 993.83, -140.04, 769.51, 923.29, -123.64, 187.15, 923.29),
            (246.98, 1980.50, 894.57, -134.61, 528.46, 894.57, -122.21, 151.94, 894.57),
        ),
    ),
    "Hopper-v5": (
        (0.075, 1.0, 2.5),
        (
            (3375.36, 3083.95, 3375.16, 3375.36, 3083.95, 3375.16, 3375.36, 3083.95, 3375.16),
            (2995.66, 3071.65, 2423.49, 644.38, 300.04, 2423.49, 446.09, 138.30, 2423.49),
            (2523.30, 3048.95, 974.06, 197.87, 113.72, 974.06, 132.62, 88.18, 974.06),
            (2535.07, 3002.06, 234.50, 130.91, 105.11, 234.50, 84.074, 68.42, 234.50),
            (2403.02, 2874.59, 31.34, 93.63, 100.54, 31.34, 62.41, 44.60, 31.34),
        ),
    ),
    "Reacher-v5": (
        (1.5, 2.5, 7.5),
        (
            (-4.17, -4.41, -4.17, -4.17, -4.41, -4.17, -4.17, -4.41, -4.17),
            (-9.69, -9.62, -4.17, -9.44, -9.25, -4.12, -9.52, -9.86, -4.29),
            (-14.71, -14.40, -4.29, -14.76, -14.25, -4.59, -14.55, -14.11, -4.28),
            (-18.72, -17.88, -4.42, -18.54, -18.14, -4.58, -19.46, -18.87, -4.46),
            (-22.41, -21.26, -7.60, -22.27, -21.32, -7.38, -22.34, -21.32, -7.24),
        ),
    ),
}

PAPER_TASKS = tuple(_PRINTED)

#: (task, eps, attack_rate, defender) -> the paper's mean return.
PAPER: dict[tuple[str, float, float, str], float] = {
    (task, eps, rate, defender): float(row[3 * e + d])
    for task, (eps_levels, rows) in _PRINTED.items()
    for rate, row in zip(ATTACK_RATES, rows)
    for e, eps in enumerate(eps_levels)
    for d, defender in enumerate(DEFENDERS)
}


def paper_eps(task: str) -> tuple[float, ...]:
    """The paper's three eps levels of ``task``, or () for a task not in Table 1."""
    return _PRINTED[task][0] if task in _PRINTED else ()


def paper_table() -> pd.DataFrame:
    """Table 1 as a DataFrame: index (task, eps, attack_rate), columns DDPG / SA-DDPG / OSRL."""
    s = pd.Series(PAPER)
    s.index.names = ["task", "eps", "attack_rate", "defender"]
    return s.unstack("defender")[list(DEFENDERS)]


# Victim-name prefixes of each Table 1 family: the paper's own, then its TD3 stand-in.
_VANILLA = ("ddpg-", "td3-")
_ROBUST = ("sa-ddpg-", "sa-td3-")
_STAND_INS = (_VANILLA[1], _ROBUST[1])


def defender_of(victim: str, shield: str) -> str | None:
    """Which Table 1 column a (victim, shield) pair fills, or None (TD3 victims stand in for DDPG ones)."""
    if victim.startswith(_ROBUST):
        return "SA-DDPG" if shield == NO_SHIELD else None
    if victim.startswith(_VANILLA):
        if shield == NO_SHIELD:
            return "DDPG"
        if shield.startswith("osrl-paper"):
            return "OSRL"
    return None


def _select(df: pd.DataFrame, attacker: str, schedule: str | None) -> pd.DataFrame:
    """The rows that enter Table 1, with a ``defender`` column and rounded eps / attack_rate."""
    df = df.copy()
    df["eps"] = df["eps"].astype(float).round(_DECIMALS)
    df["attack_rate"] = df["attack_rate"].astype(float).round(_DECIMALS)
    df["defender"] = [defender_of(str(v), str(s)) for v, s in zip(df["victim"], df["shield"])]
    # A TD3 stand-in only fills a (task, column) that has no rows of the paper's own algorithm.
    stand_in = df["victim"].astype(str).str.startswith(_STAND_INS)
    has_own = df[~stand_in & df["defender"].notna()].groupby(["task", "defender"]).size()
    covered = [(t, d) in has_own.index for t, d in zip(df["task"], df["defender"])]
    df.loc[stand_in & pd.Series(covered, index=df.index), "defender"] = None
    # A clean cell is stored once per (task, victim, shield, eps) as attacker "none", rate 0 (see
    # tournament.config); an attacked cell at rate 0 cannot exist, so rate 0 is only ever the clean rows.
    clean = (df["attacker"] == NO_ATTACKER) & (df["attack_rate"] == 0.0)
    attacked = (df["attacker"] == attacker) & (df["attack_rate"] > 0.0)
    if schedule is not None and "schedule" in df.columns:
        attacked &= df["schedule"] == schedule
    return df[df["defender"].notna() & (clean | attacked)]


def _grid(tasks: Iterable[str], rows: pd.DataFrame) -> pd.MultiIndex:
    """Every (task, eps, rate) of the table: the paper's eps and rates, plus any others found in ``rows``."""
    keys = []
    for task in tasks:
        here = rows[rows["task"] == task]
        eps_levels = sorted({round(float(e), _DECIMALS) for e in paper_eps(task)} | set(here["eps"]))
        rates = sorted(set(ATTACK_RATES) | set(here["attack_rate"]))
        keys += [(task, e, r) for e in eps_levels for r in rates]
    return pd.MultiIndex.from_tuples(keys, names=["task", "eps", "attack_rate"])


def ours_table(df: pd.DataFrame, attacker: str = "fgsm-critic", schedule: str | None = "bernoulli") -> pd.DataFrame:
    """Map episode rows onto the layout of Table 1.

    Args:
        df: episode rows (:func:`osrl_arena.leaderboard.io.load_episodes`), one tournament's worth: rows of
            several tournaments with the same cells would be pooled.
        attacker: the attacker of the attacked cells (the paper's FGSM is ``fgsm-critic``).
        schedule: the attack schedule of the attacked cells, or None for any.

    Returns:
        DataFrame with index (task, eps, attack_rate) over every task in ``df`` that has a Table 1 row, its
        paper eps levels and the rates 0/.25/.5/.75/1 (plus any other eps or rate found), and columns
        (defender, stat) for defender in DDPG / SA-DDPG / OSRL and stat in mean / std / n. Rate 0 comes from
        the clean rows; std is the sample std (ddof=1, NaN for n = 1); a missing cell has n = 0 and NaN.
        Several victims or shields that map to one defender are pooled.
    """
    rows = _select(df, attacker, schedule)
    tasks = [t for t in dict.fromkeys(df["task"].astype(str)) if t in set(rows["task"])]
    grid = _grid(tasks, rows)
    columns = pd.MultiIndex.from_product([DEFENDERS, STATS], names=["defender", "stat"])
    if rows.empty:
        return pd.DataFrame(index=grid, columns=columns, dtype=float)
    stats = rows.groupby(["task", "eps", "attack_rate", "defender"])["return"].agg(["mean", "std", "count"])
    stats = stats.rename(columns={"count": "n"})
    out = stats.unstack("defender").swaplevel(axis=1)
    out = out.reindex(index=grid, columns=columns)
    for d in DEFENDERS:
        out[(d, "n")] = out[(d, "n")].fillna(0).astype(int)
    return out


def _num(v: float) -> str:
    """A paper value as printed (no float noise, no forced decimals)."""
    return f"{v:.10g}"


def _ours(mean: float, std: float) -> str:
    # Two decimals where returns are small (Reacher's are around -4), one elsewhere.
    digits = 2 if abs(mean) < 100 else 1
    std_text = f"{0.0 if math.isnan(std) else std:.{digits}f}"
    return f"{mean:.{digits}f} ± {std_text}"


def _order(a: float, b: float, se: float = 0.0) -> str:
    """'>', '<' or '≈' for a vs b: equal within 0.5% of their scale (the paper's 1000 vs 997.84) or 2 SE."""
    tol = max(0.005 * max(abs(a), abs(b)), 2.0 * se)
    if abs(a - b) <= tol:
        return "≈"
    return ">" if a > b else "<"


def _rate_label(rate: float) -> str:
    return f"{100 * rate:g}%"


def _agreement(task: str, eps: float, ours: pd.DataFrame | None) -> str:
    """One bullet: the ordering of OSRL vs each baseline, ours and the paper's, at 25% and over all rates.

    ``ours`` is :func:`ours_table` of one task (index eps, attack_rate), or None.
    """
    parts, totals = [], []
    for base in ("DDPG", "SA-DDPG"):
        agree = compared = 0
        at_25 = f"OSRL vs {base} at 25%: {MISSING}"
        for rate in ATTACK_RATES[1:]:
            p_osrl, p_base = PAPER.get((task, eps, rate, "OSRL")), PAPER.get((task, eps, rate, base))
            key = (eps, rate)
            if ours is None or p_osrl is None or p_base is None or key not in ours.index:
                continue
            cell = ours.loc[key]
            n_o, n_b = int(cell[("OSRL", "n")]), int(cell[(base, "n")])
            if n_o == 0 or n_b == 0:
                continue
            # Squared standard error of the difference; a lone episode (std NaN) adds nothing.
            var = sum(np.nan_to_num(cell[(d, "std")]) ** 2 / n for d, n in (("OSRL", n_o), (base, n_b)))
            mine = _order(cell[("OSRL", "mean")], cell[(base, "mean")], math.sqrt(var))
            theirs = _order(p_osrl, p_base)
            compared += 1
            agree += mine == theirs
            if rate == 0.25:
                verdict = "agrees" if mine == theirs else "differs"
                at_25 = f"OSRL vs {base} at 25% {verdict} (ours OSRL {mine} {base}, paper OSRL {theirs} {base})"
        parts.append(at_25)
        totals.append(f"{agree}/{compared} vs {base}" if compared else f"{MISSING} vs {base}")
    if all(t.startswith(MISSING) for t in totals):
        return f"- ε = {_num(eps)}: nothing to compare (our OSRL or baseline cells are missing)."
    return f"- ε = {_num(eps)}: " + "; ".join(parts) + f". Orderings agreeing over 25–100%: {', '.join(totals)}."


def markdown_table(
    df: pd.DataFrame,
    tasks: Sequence[str] | None = None,
    attacker: str = "fgsm-critic",
    schedule: str | None = "bernoulli",
) -> str:
    """Our returns next to Table 1's, per task, in the paper's layout.

    Args:
        df: episode rows, as for :func:`ours_table`.
        tasks: the tasks to show, in order; default: the four of Table 1, then any other task in ``df``.
        attacker, schedule: as for :func:`ours_table`.

    Returns:
        Markdown: per task a table (rows: attack rate; columns: DDPG / SA-DDPG / OSRL at each eps) whose
        cells read "ours mean ± std (paper)", "—" where a side is missing, then which of our victims and
        shields fill each column, the episodes per cell, and whether the ordering of OSRL against each
        baseline (>, <, ≈ within 0.5% or two standard errors) agrees with the paper's.
    """
    ours = ours_table(df, attacker, schedule)
    rows = _select(df, attacker, schedule)
    ours_tasks = list(dict.fromkeys(ours.index.get_level_values("task")))
    if tasks is None:
        tasks = list(PAPER_TASKS) + [t for t in ours_tasks if t not in PAPER_TASKS]
    out = [f"Returns under `{attacker}`: ours mean ± std over episodes (the paper's Table 1 value).", ""]
    for task in tasks:
        mine = ours.xs(task, level="task") if task in ours_tasks else None
        eps_levels = sorted(set(paper_eps(task)) | (set(mine.index.get_level_values("eps")) if mine is not None else set()))
        rates = sorted(set(ATTACK_RATES) | (set(mine.index.get_level_values("attack_rate")) if mine is not None else set()))
        out += [f"### {task}", ""]
        header = ["Attack rate"] + [f"ε = {_num(e)} {d}" for e in eps_levels for d in DEFENDERS]
        out += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
        for rate in rates:
            cells = [_rate_label(rate)]
            for e in eps_levels:
                for d in DEFENDERS:
                    paper = PAPER.get((task, e, rate, d))
                    paper_text = MISSING if paper is None else _num(paper)
                    ours_text = MISSING
                    if mine is not None and (e, rate) in mine.index and mine.loc[(e, rate), (d, "n")] > 0:
                        ours_text = _ours(mine.loc[(e, rate), (d, "mean")], mine.loc[(e, rate), (d, "std")])
                    cells.append(MISSING if ours_text == paper_text == MISSING else f"{ours_text} ({paper_text})")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        here = rows[rows["task"] == task]
        if here.empty:
            out += [f"No episodes of {task} in the store: every \"ours\" is {MISSING}.", ""]
        else:
            sources = []
            for d in DEFENDERS:
                used = here[here["defender"] == d]
                pairs = sorted({f"{v} + {s}" for v, s in zip(used["victim"], used["shield"])})
                pooled = " (pooled)" if len(pairs) > 1 else ""
                sources.append(f"{d} = {', '.join(pairs) if pairs else MISSING}{pooled}")
            n = np.array([mine[(d, "n")].to_numpy() for d in DEFENDERS]).ravel()
            n = n[n > 0]
            n_text = f"{n.min()}" if n.min() == n.max() else f"{n.min()}–{n.max()}"
            out += [f"Ours: {'; '.join(sources)}. Episodes per cell: {n_text}.", ""]
        if task in PAPER_TASKS and not here.empty:
            out += ["Agreement with the paper:", ""]
            out += [_agreement(task, e, mine) for e in paper_eps(task)]
            out.append("")
    return "\n".join(out).rstrip() + "\n"
