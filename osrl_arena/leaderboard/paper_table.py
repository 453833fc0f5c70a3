"""The OSRL paper's Table 1 as data, and our episodes in its layout.

Table 1 of the paper gives, per task, the mean return of three defenders under FGSM at three eps levels and
attack rates 0/25/50/75/100%:

- ``DDPG``: a plain DDPG victim (ours: a victim named ``ddpg-*`` behind the ``passthrough`` shield);
- ``SA-DDPG``: the SA-MDP-regularised victim of Zhang et al. (2020) (ours: ``sa-ddpg-*`` + ``passthrough``);
- ``OSRL``: the DDPG victim behind the OSRL shield (ours: ``ddpg-*`` + a shield named ``osrl-paper*``).

Beyond the paper's three, two extra columns: ``SA-DDPG (SGLD)`` (SA_DDPG's SGLD-regularised agent) and
``OSRL (calibrated)`` (the DDPG victim behind ``osrl-calibrated*``).

Victims fill the columns by tier: SA_DDPG's released agents first (``zhang2020-ddpg-*`` for DDPG and OSRL,
``zhang2020-sa-ddpg-convex-*`` for SA-DDPG, ``zhang2020-sa-ddpg-sgld-*`` for SGLD: by every sign the paper's
own), then the ones trained here (``ddpg-*``, ``sa-ddpg-*``), then TD3-family stand-ins (``td3-*``,
``sa-td3-*``). A lower tier fills a (task, column) only where no higher tier has rows. A layout variant of a
task (``sa_ddpg/Ant-v5``) takes the paper's row of the task whose physics it steps (``Ant-v5``).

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
#: Columns beyond the paper's: SA_DDPG's SGLD agent, and OSRL with a calibrated beta.
EXTRA_DEFENDERS = ("SA-DDPG (SGLD)", "OSRL (calibrated)")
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


def paper_task(task: str) -> str:
    """The Table 1 row of ``task``: the task itself, or for a layout variant the task whose physics it steps."""
    from osrl_arena.env.tasks import TASKS

    return TASKS[task].base_task if task in TASKS else task


def paper_eps(task: str) -> tuple[float, ...]:
    """The paper's three eps levels of ``task``, or () for a task not in Table 1."""
    key = paper_task(task)
    return _PRINTED[key][0] if key in _PRINTED else ()


def paper_value(task: str, eps: float, rate: float, defender: str) -> float | None:
    return PAPER.get((paper_task(task), eps, rate, defender))


def paper_table() -> pd.DataFrame:
    """Table 1 as a DataFrame: index (task, eps, attack_rate), columns DDPG / SA-DDPG / OSRL."""
    s = pd.Series(PAPER)
    s.index.names = ["task", "eps", "attack_rate", "defender"]
    return s.unstack("defender")[list(DEFENDERS)]


# Victim-name prefixes by tier (module docstring): (vanilla, robust convex, robust SGLD) per tier.
_TIERS = (
    ("zhang2020-ddpg-", "zhang2020-sa-ddpg-convex-", "zhang2020-sa-ddpg-sgld-"),
    ("ddpg-", "sa-ddpg-", None),
    ("td3-", "sa-td3-", None),
)


def _tier(victim: str) -> tuple[int, str] | None:
    """(tier, family) of a victim name: family ``vanilla``, ``robust`` or ``sgld``; None if in no family."""
    for tier, prefixes in enumerate(_TIERS):
        for family, prefix in zip(("vanilla", "robust", "sgld"), prefixes):
            if prefix and victim.startswith(prefix):
                return tier, family
    return None


def defender_of(victim: str, shield: str) -> str | None:
    """Which Table 1 column a (victim, shield) pair fills, or None (TD3 victims stand in for DDPG ones)."""
    tier = _tier(victim)
    if tier is None:
        return None
    family = tier[1]
    if family in ("robust", "sgld"):
        return ("SA-DDPG" if family == "robust" else "SA-DDPG (SGLD)") if shield == NO_SHIELD else None
    if shield == NO_SHIELD:
        return "DDPG"
    if shield.startswith("osrl-paper"):
        return "OSRL"
    if shield.startswith("osrl-calibrated"):
        return "OSRL (calibrated)"
    return None


def _select(df: pd.DataFrame, attacker: str, schedule: str | None) -> pd.DataFrame:
    """The rows that enter Table 1, with a ``defender`` column and rounded eps / attack_rate."""
    df = df.copy()
    df["eps"] = df["eps"].astype(float).round(_DECIMALS)
    df["attack_rate"] = df["attack_rate"].astype(float).round(_DECIMALS)
    df["defender"] = [defender_of(str(v), str(s)) for v, s in zip(df["victim"], df["shield"])]
    # A lower tier only fills a (task, column) that has no rows of a higher one.
    df["_tier"] = [(_tier(str(v)) or (len(_TIERS), ""))[0] for v in df["victim"]]
    best = df[df["defender"].notna()].groupby(["task", "defender"])["_tier"].min()
    top = [best.get((t, d), -1) for t, d in zip(df["task"], df["defender"])]
    df.loc[df["_tier"] != pd.Series(top, index=df.index), "defender"] = None
    df = df.drop(columns="_tier")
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


def mean_ci(x: np.ndarray, conf: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """The percentile-bootstrap interval of the mean of ``x`` (2000 resamples, seeded); (mean, mean) when constant."""
    from scipy import stats

    x = np.asarray(x, dtype=float)
    if len(x) < 2 or np.all(x == x[0]):
        return float(x.mean()), float(x.mean())
    res = stats.bootstrap((x,), np.mean, n_resamples=2000, confidence_level=conf, method="percentile",
                          random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def ours_table(
    df: pd.DataFrame,
    attacker: str = "fgsm-critic",
    schedule: str | None = "bernoulli",
    defenders: Sequence[str] = DEFENDERS,
    ci: bool = False,
) -> pd.DataFrame:
    """Map episode rows onto the layout of Table 1.

    Args:
        df: episode rows (:func:`osrl_arena.leaderboard.io.load_episodes`), one tournament's worth: rows of
            several tournaments with the same cells would be pooled.
        attacker: the attacker of the attacked cells (the paper's FGSM is ``fgsm-critic``).
        schedule: the attack schedule of the attacked cells, or None for any.
        defenders: the columns (:data:`DEFENDERS`, and any of :data:`EXTRA_DEFENDERS`).
        ci: add stats ``lo`` and ``hi``, the 95% percentile-bootstrap interval of the mean (:func:`mean_ci`).

    Returns:
        DataFrame with index (task, eps, attack_rate) over every task in ``df`` that has a Table 1 row, its
        paper eps levels and the rates 0/.25/.5/.75/1 (plus any other eps or rate found), and columns
        (defender, stat) for defender in DDPG / SA-DDPG / OSRL and stat in mean / std / n. Rate 0 comes from
        the clean rows; std is the sample std (ddof=1, NaN for n = 1); a missing cell has n = 0 and NaN.
        Several victims or shields that map to one defender are pooled.
    """
    rows = _select(df, attacker, schedule)
    rows = rows[rows["defender"].isin(list(defenders))]
    tasks = [t for t in dict.fromkeys(df["task"].astype(str)) if t in set(rows["task"])]
    grid = _grid(tasks, rows)
    names = STATS + (("lo", "hi") if ci else ())
    columns = pd.MultiIndex.from_product([list(defenders), names], names=["defender", "stat"])
    if rows.empty:
        return pd.DataFrame(index=grid, columns=columns, dtype=float)
    groups = rows.groupby(["task", "eps", "attack_rate", "defender"])["return"]
    stats = groups.agg(["mean", "std", "count"]).rename(columns={"count": "n"})
    if ci:
        bounds = groups.apply(lambda x: mean_ci(x.to_numpy()))
        stats["lo"] = [b[0] for b in bounds.reindex(stats.index)]
        stats["hi"] = [b[1] for b in bounds.reindex(stats.index)]
    out = stats.unstack("defender").swaplevel(axis=1)
    out = out.reindex(index=grid, columns=columns)
    for d in defenders:
        out[(d, "n")] = out[(d, "n")].fillna(0).astype(int)
    return out


def _num(v: float) -> str:
    """A paper value as printed (no float noise, no forced decimals)."""
    return f"{v:.10g}"


def _ours(mean: float, std: float, ci: tuple[float, float] | None = None) -> str:
    # Two decimals where returns are small (Reacher's are around -4), one elsewhere.
    digits = 2 if abs(mean) < 100 else 1
    if ci is not None:
        return f"{mean:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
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
            p_osrl, p_base = paper_value(task, eps, rate, "OSRL"), paper_value(task, eps, rate, base)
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
    defenders: Sequence[str] = DEFENDERS,
    ci: bool = False,
) -> str:
    """Our returns next to Table 1's, per task, in the paper's layout.

    Args:
        df: episode rows, as for :func:`ours_table`.
        tasks: the tasks to show, in order; default: the four of Table 1, then any other task in ``df``.
        attacker, schedule, defenders: as for :func:`ours_table`.
        ci: cells read "mean [95% CI]" instead of "mean ± std".

    Returns:
        Markdown: per task a table (rows: attack rate; columns: DDPG / SA-DDPG / OSRL at each eps) whose
        cells read "ours mean ± std (paper)", "—" where a side is missing, then which of our victims and
        shields fill each column, the episodes per cell, and whether the ordering of OSRL against each
        baseline (>, <, ≈ within 0.5% or two standard errors) agrees with the paper's.
    """
    ours = ours_table(df, attacker, schedule, defenders, ci)
    rows = _select(df, attacker, schedule)
    rows = rows[rows["defender"].isin(list(defenders))]
    ours_tasks = list(dict.fromkeys(ours.index.get_level_values("task")))
    if tasks is None:
        covered = {paper_task(t) for t in ours_tasks}
        tasks = [t for p in PAPER_TASKS for t in ([x for x in ours_tasks if paper_task(x) == p] or [p])]
        tasks += [t for t in ours_tasks if t not in tasks and paper_task(t) not in covered - {t}]
    what = "mean [95% bootstrap CI]" if ci else "mean ± std"
    out = [f"Returns under `{attacker}`: ours {what} over episodes (the paper's Table 1 value).", ""]
    for task in tasks:
        mine = ours.xs(task, level="task") if task in ours_tasks else None
        eps_levels = sorted(set(paper_eps(task)) | (set(mine.index.get_level_values("eps")) if mine is not None else set()))
        rates = sorted(set(ATTACK_RATES) | (set(mine.index.get_level_values("attack_rate")) if mine is not None else set()))
        out += [f"### {task}", ""]
        header = ["Attack rate"] + [f"ε = {_num(e)} {d}" for e in eps_levels for d in defenders]
        out += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
        for rate in rates:
            cells = [_rate_label(rate)]
            for e in eps_levels:
                for d in defenders:
                    paper = paper_value(task, e, rate, d)
                    paper_text = MISSING if paper is None else _num(paper)
                    ours_text = MISSING
                    if mine is not None and (e, rate) in mine.index and mine.loc[(e, rate), (d, "n")] > 0:
                        cell = mine.loc[(e, rate)]
                        bounds = (cell[(d, "lo")], cell[(d, "hi")]) if ci else None
                        ours_text = _ours(cell[(d, "mean")], cell[(d, "std")], bounds)
                    cells.append(MISSING if ours_text == paper_text == MISSING else f"{ours_text} ({paper_text})")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        here = rows[rows["task"] == task]
        if here.empty:
            out += [f"No episodes of {task} in the store: every \"ours\" is {MISSING}.", ""]
        else:
            sources = []
            for d in defenders:
                used = here[here["defender"] == d]
                pairs = sorted({f"{v} + {s}" for v, s in zip(used["victim"], used["shield"])})
                pooled = " (pooled)" if len(pairs) > 1 else ""
                sources.append(f"{d} = {', '.join(pairs) if pairs else MISSING}{pooled}")
            n = np.array([mine[(d, "n")].to_numpy() for d in defenders]).ravel()
            n = n[n > 0]
            n_text = f"{n.min()}" if n.min() == n.max() else f"{n.min()}–{n.max()}"
            out += [f"Ours: {'; '.join(sources)}. Episodes per cell: {n_text}.", ""]
        if paper_task(task) in PAPER_TASKS and not here.empty:
            out += ["Agreement with the paper:", ""]
            out += [_agreement(task, e, mine) for e in paper_eps(task)]
            out.append("")
    return "\n".join(out).rstrip() + "\n"


# ------------------------------------------------------------------------------------- the paper's claims

#: Tolerances of :func:`check_claims`, stated with each verdict.
FLAT_TOL = 0.10  # C1: OSRL's means across eps differ by at most 10% of the clean DDPG return
COLLAPSE = 0.5  # C2: "collapses" = loses at least half of |clean DDPG return|


def check_claims(df: pd.DataFrame, attacker: str = "fgsm-critic", schedule: str | None = "bernoulli") -> list[str]:
    """The paper's four claims about Table 1, tested on our rows, one line per (claim, task): held / not held.

    * C1: OSRL's return is flat across eps at a fixed attack rate (25/50/75%): max - min of its means over the
      three eps at most :data:`FLAT_TOL` x the clean DDPG return.
    * C2: DDPG collapses at the largest eps: at every rate >= 25% it loses at least :data:`COLLAPSE` x |clean return|.
    * C3: OSRL beats DDPG and SA-DDPG at the largest eps for rates <= 75%: its 95% CI above both baselines'.
    * C4: OSRL is weak at high rates of the smallest eps: at 100% its mean is below DDPG's.
    """
    t = ours_table(df, attacker, schedule, DEFENDERS, ci=True)
    out = []
    for task in dict.fromkeys(t.index.get_level_values("task")):
        mine = t.xs(task, level="task")
        counts = mine.xs("n", axis=1, level="stat").sum(axis=1).groupby(level="eps").sum()
        eps = sorted(float(e) for e, k in counts.items() if k > 0)  # the eps levels with episodes
        if len(eps) < 2:
            continue
        small, large = eps[0], eps[-1]

        def get(e: float, r: float, d: str, stat: str = "mean") -> float:
            return float(mine.loc[(e, r), (d, stat)]) if (e, r) in mine.index else float("nan")

        clean = get(small, 0.0, "DDPG")
        scale = abs(clean) if clean == clean and clean != 0 else 1.0
        for label, verdict, numbers in (
            ("C1 OSRL flat across eps", *_c1(get, eps, scale)),
            ("C2 DDPG collapses at the largest eps", *_c2(get, large, clean)),
            ("C3 OSRL beats DDPG and SA-DDPG at the largest eps, rates <= 75%", *_c3(get, large)),
            ("C4 OSRL weak at 100% of the smallest eps", *_c4(get, small)),
        ):
            out.append(f"{task}: {label}: {verdict} ({numbers})")
    return out


def _verdict(ok: bool | None) -> str:
    return "not testable" if ok is None else ("held" if ok else "NOT held")


def _c1(get, eps, scale):
    parts, oks = [], []
    for r in ATTACK_RATES[1:4]:
        m = [get(e, r, "OSRL") for e in eps]
        if any(v != v for v in m):
            continue
        spread = max(m) - min(m)
        oks.append(spread <= FLAT_TOL * scale)
        parts.append(f"{_rate_label(r)}: " + " / ".join(f"{v:.1f}" for v in m) + f", spread {spread:.1f}")
    tol = f"tolerance {FLAT_TOL:g} x clean DDPG {scale:.1f}"
    return _verdict(all(oks) if oks else None), "; ".join(parts + [tol])


def _c2(get, large, clean):
    m = {r: get(large, r, "DDPG") for r in ATTACK_RATES[1:]}
    m = {r: v for r, v in m.items() if v == v}
    threshold = clean - COLLAPSE * abs(clean)  # half of the clean return lost (for negative returns too)
    ok = all(v < threshold for v in m.values()) if m and clean == clean else None
    text = ", ".join(f"{_rate_label(r)} {v:.1f}" for r, v in m.items())
    return _verdict(ok), f"eps {_num(large)}: {text}; clean {clean:.1f}, threshold {threshold:.1f} (clean - {COLLAPSE:g} x |clean|)"


def _c3(get, large):
    parts, oks = [], []
    for r in ATTACK_RATES[1:4]:
        lo = get(large, r, "OSRL", "lo")
        highs = {d: get(large, r, d, "hi") for d in ("DDPG", "SA-DDPG")}
        if lo != lo or any(v != v for v in highs.values()):
            continue
        oks.append(all(lo > h for h in highs.values()))
        parts.append(
            f"{_rate_label(r)}: OSRL {get(large, r, 'OSRL'):.1f} [lo {lo:.1f}] vs DDPG hi {highs['DDPG']:.1f}, "
            f"SA-DDPG hi {highs['SA-DDPG']:.1f}"
        )
    return _verdict(all(oks) if oks else None), f"eps {_num(large)}: " + "; ".join(parts)


def _c4(get, small):
    o, d = get(small, 1.0, "OSRL"), get(small, 1.0, "DDPG")
    ok = None if o != o or d != d else o < d
    return _verdict(ok), f"eps {_num(small)}, 100%: OSRL {o:.1f} vs DDPG {d:.1f}"
