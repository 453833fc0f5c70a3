"""Pure leaderboard metrics: normalisation, interval estimates, payoff matrices, the zero-sum game, ratings.

Every function here is a function of its arguments only (no I/O, no global random state), in the manner of
rliable's ``metrics.py``: array shapes are stated in the docstrings and randomness enters through an explicit
``rng`` (a seed or a ``numpy.random.Generator``).

Input is a frame of *episode rows* (see :mod:`osrl_arena.leaderboard.io`), one row per episode, with columns
``task, victim, attacker, shield, eps, attack_rate, schedule, episode, seed, return, length,
attacked_steps, detections``.

Conventions used throughout:

* A *no-attack* episode is one with ``attacker == "none"`` or ``attack_rate == 0``; its ``eps`` means
  nothing and is ignored (the OSRL paper's Table 1 shows the same 0% row under every eps).
* A *clean* episode is a no-attack episode with ``shield == "passthrough"``: the victim alone.
* A *defender* is what the attacker faces: a victim with a shield, labelled ``"ddpg+osrl"``, or just
  ``"ddpg"`` when the shield is ``passthrough`` (the OSRL paper's Figure 5 compares DDPG, SA-DDPG and
  DDPG+OSRL this way).
* A *diagnostic* is a shield that reads the arena's attacked flag (an oracle, :func:`is_diagnostic`): it
  bounds what a defence can do and is not one, so the tables show it apart and never rank it.
* Payoff matrices are indexed attackers x shields (or defenders) and hold the *shield's* payoff, the mean
  normalised return; the attacker wants it low.
"""

from __future__ import annotations

import inspect
import re
from typing import Literal

import numpy as np
import pandas as pd
from scipy import optimize, stats

from osrl_arena.errors import ArenaError

NO_ATTACKER = "none"
NO_SHIELD = "passthrough"
EPISODE_COLUMNS = (
    "task",
    "victim",
    "attacker",
    "shield",
    "eps",
    "attack_rate",
    "schedule",
    "episode",
    "seed",
    "return",
    "length",
    "attacked_steps",
    "detections",
)

SeedLike = int | np.random.Generator | None


# ----------------------------------------------------------------------------------------------------------
# Row helpers


def no_attack_mask(df: pd.DataFrame) -> pd.Series:
    """Boolean Series: which rows are no-attack episodes (``attacker == "none"`` or ``attack_rate == 0``)."""
    return (df["attacker"] == NO_ATTACKER) | (df["attack_rate"] == 0)


def defender_labels(df: pd.DataFrame) -> pd.Series:
    """Series of defender labels: ``victim`` under ``passthrough``, else ``victim+shield``."""
    plain = df["shield"] == NO_SHIELD
    return df["victim"].astype(str).where(plain, df["victim"].astype(str) + "+" + df["shield"].astype(str))


_DIAGNOSTIC = re.compile(r"(?<![a-z0-9])oracle(?![a-z0-9])")


def is_diagnostic(label: str) -> bool:
    """Whether a shield or defender label names a diagnostic: a shield preset with the word ``oracle`` in its
    name (``osrl-oracle-v1``, ``ddpg+osrl-oracle-sim-v1``, or a mixture with such a member), which reads the
    arena's attacked flag (the presets keep that word for those presets alone)."""
    return bool(_DIAGNOSTIC.search(str(label)))


def _require_columns(df: pd.DataFrame, columns: tuple[str, ...], what: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ArenaError(
            f"{what} needs episode columns {', '.join(missing)}, which the frame lacks "
            f"(it has {', '.join(map(str, df.columns))}); load it with osrl_arena.leaderboard.load_episodes"
        )


def _label_order(labels, first: str) -> list[str]:
    """Sorted labels, with ``first`` (the no-attack / no-shield reference) put first when present."""
    labels = sorted(set(map(str, labels)))
    return ([first] if first in labels else []) + [x for x in labels if x != first]


# ----------------------------------------------------------------------------------------------------------
# Normalisation


def normalised_returns(df: pd.DataFrame) -> pd.DataFrame:
    """Add the normalised return of each episode; the input is not modified.

    The clean return ``c`` of a (task, victim) is the mean ``return`` of its clean episodes (no attack,
    ``shield == "passthrough"``, any eps). The normalised return is::

        norm_return = 1 + (return - c) / |c|

    which is ``return / c`` whenever ``c > 0`` (every MuJoCo task but Reacher), and stays increasing in the
    return when ``c < 0``: Reacher's returns are negative (clean -4.2, attacked -22 in the OSRL paper's
    Table 1), where ``return / c`` would score the attacked agent 5.3, better than clean. With this form it
    scores 1 - 17.8/4.2 = -3.3. Either way 1 means "as good as the unattacked victim".

    Where a (task, victim) has no clean episodes, or ``c == 0``, ``norm_return`` falls back to the raw
    return and ``normalised`` is False, so tables can say which numbers are not on the common scale.

    Args:
        df: episode rows, (n_rows, ...) with at least ``task, victim, attacker, shield, attack_rate, return``.

    Returns:
        A copy of ``df`` with three more columns: ``clean_return`` (float, NaN where none),
        ``norm_return`` (float) and ``normalised`` (bool).
    """
    _require_columns(df, ("task", "victim", "attacker", "shield", "attack_rate", "return"), "normalised_returns")
    out = df.copy()
    clean = no_attack_mask(out) & (out["shield"] == NO_SHIELD)
    ref = out.loc[clean].groupby(["task", "victim"])["return"].mean().rename("clean_return")
    out = out.drop(columns=["clean_return", "norm_return", "normalised"], errors="ignore")
    out = out.join(ref, on=["task", "victim"])
    c = out["clean_return"].to_numpy(dtype=float)
    r = out["return"].to_numpy(dtype=float)
    ok = np.isfinite(c) & (c != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.where(ok, 1.0 + (r - c) / np.abs(c), r)
    out["norm_return"] = norm
    out["normalised"] = ok
    return out


def _with_value(df: pd.DataFrame, value: str) -> pd.DataFrame:
    if value not in df.columns:
        if value == "norm_return":
            return normalised_returns(df)
        raise ArenaError(f"unknown value column {value!r}: expected one of {', '.join(map(str, df.columns))}")
    return df


# ----------------------------------------------------------------------------------------------------------
# Interval estimates


def _bootstrap_rng_kwargs(rng: np.random.Generator) -> dict:
    # scipy >= 1.15 takes `rng`; older releases (the project allows scipy >= 1.11) take `random_state`.
    params = inspect.signature(stats.bootstrap).parameters
    return {"rng": rng} if "rng" in params else {"random_state": rng}


def _mean_and_iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.stack([np.mean(x, axis=axis), stats.trim_mean(x, 0.25, axis=axis)])


def interval_estimates(
    scores,
    rng: SeedLike,
    reps: int = 2000,
    conf: float = 0.95,
    method: Literal["percentile", "BCa", "basic"] = "percentile",
) -> dict[str, tuple[float, float, float]]:
    """Point estimates and bootstrap confidence intervals of the mean and the interquartile mean (IQM).

    The IQM is the mean of the middle 50% of scores (``scipy.stats.trim_mean(x, 0.25)``), as in rliable
    (Agarwal et al. 2021), robust to the few episodes that end early. Both statistics are computed on the same
    ``reps`` resamples of ``scipy.stats.bootstrap``.

    Args:
        scores: (n,) scores, e.g. the normalised returns of one matrix cell's episodes; NaNs are dropped.
        rng: seed or ``numpy.random.Generator`` for the resampling.
        reps: number of bootstrap resamples.
        conf: confidence level of the intervals, in (0, 1).
        method: ``scipy.stats.bootstrap`` method; percentile is rliable's default.

    Returns:
        ``{"mean": (point, lo, hi), "iqm": (point, lo, hi)}``. With one score the interval is
        ``(nan, nan)``; with all scores equal it is ``(point, point)``.
    """
    x = np.asarray(scores, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    if x.size == 0:
        raise ArenaError("interval_estimates needs at least one finite score, got none")
    if not 0 < conf < 1:
        raise ArenaError(f"conf must be in (0, 1), got {conf}")
    if reps < 1:
        raise ArenaError(f"reps must be >= 1, got {reps}")
    point = _mean_and_iqm(x)
    if x.size == 1:
        lo = hi = np.full(2, np.nan)
    elif np.all(x == x[0]):
        lo = hi = point
    else:
        res = stats.bootstrap(
            (x,),
            _mean_and_iqm,
            n_resamples=reps,
            confidence_level=conf,
            method=method,
            vectorized=True,
            **_bootstrap_rng_kwargs(np.random.default_rng(rng)),
        )
        lo, hi = np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
    return {
        "mean": (float(point[0]), float(lo[0]), float(hi[0])),
        "iqm": (float(point[1]), float(lo[1]), float(hi[1])),
    }


# ----------------------------------------------------------------------------------------------------------
# Payoff matrices


def cell_rows(
    df: pd.DataFrame,
    task: str,
    eps: float,
    victim: str | None = None,
    *,
    attack_rate: float | None = None,
    by: Literal["shield", "defender"] = "shield",
    include_no_attack: bool = True,
) -> pd.DataFrame:
    """The episode rows behind one attacker x shield matrix, labelled by cell.

    Selected: the attack episodes of ``task`` at ``eps`` (``np.isclose``), of ``victim`` if given, at
    ``attack_rate`` if given; and, with ``include_no_attack``, the task's no-attack episodes at any eps as the
    attacker ``"none"`` (an attacker may always choose not to attack: that is how a shield's false alarms
    cost it in the game), limited to the columns that the attack episodes have.

    Args:
        df: episode rows.
        by: ``"shield"`` makes the columns shields (victims pooled); ``"defender"`` makes them
            ``victim+shield`` labels (see :func:`defender_labels`).

    Returns:
        The selected rows with two more columns, ``row`` (attacker) and ``col`` (shield or defender).
    """
    _require_columns(df, ("task", "victim", "attacker", "shield", "eps", "attack_rate"), "cell_rows")
    if by not in ("shield", "defender"):
        raise ArenaError(f"by must be 'shield' or 'defender', got {by!r}")
    rows = df[df["task"] == task]
    if victim is not None:
        rows = rows[rows["victim"] == victim]
    quiet = no_attack_mask(rows)
    attacked = rows[~quiet & np.isclose(rows["eps"].to_numpy(dtype=float), float(eps))]
    if attack_rate is not None:
        attacked = attacked[np.isclose(attacked["attack_rate"].to_numpy(dtype=float), float(attack_rate))]
    attacked = attacked.assign(row=attacked["attacker"].astype(str))
    parts = [attacked.assign(col=attacked["shield"].astype(str) if by == "shield" else defender_labels(attacked))]
    if include_no_attack:
        calm = rows[quiet]
        calm = calm.assign(row=NO_ATTACKER, col=calm["shield"].astype(str) if by == "shield" else defender_labels(calm))
        parts.append(calm[calm["col"].isin(set(parts[0]["col"]))])
    return pd.concat(parts, ignore_index=True)


def matrix(
    df: pd.DataFrame,
    task: str,
    eps: float,
    victim: str | None = None,
    value: str = "norm_return",
    *,
    attack_rate: float | None = None,
    by: Literal["shield", "defender"] = "shield",
    include_no_attack: bool = True,
) -> pd.DataFrame:
    """The attacker x shield matrix of the mean ``value`` at one (task, eps).

    Aggregation, explicitly: each cell is the plain mean over its *episodes*, pooled over everything not
    fixed: the victims (unless ``victim`` is given), the attack rates (unless ``attack_rate`` is given), the
    schedules and the seeds. Every episode weighs the same, so a (victim, attack rate) with more episodes
    weighs more. Rows are chosen by :func:`cell_rows` (the ``"none"`` row holds the no-attack episodes).

    Args:
        df: episode rows; ``norm_return`` is computed if asked for and absent.
        value: the column to average, ``"norm_return"`` or ``"return"``.

    Returns:
        DataFrame (n_attackers, n_shields) of means, NaN where a pair has no episodes; ``"none"`` is the
        first row and ``"passthrough"`` (or the bare victims, with ``by="defender"``) come first in the
        columns.
    """
    df = _with_value(df, value)
    rows = cell_rows(df, task, eps, victim, attack_rate=attack_rate, by=by, include_no_attack=include_no_attack)
    if rows.empty:
        return pd.DataFrame(dtype=float)
    means = rows.groupby(["row", "col"])[value].mean().unstack("col")
    first_col = NO_SHIELD
    if by == "defender":
        bare = sorted(set(rows.loc[rows["shield"] == NO_SHIELD, "col"]))
        first_col = bare[0] if bare else NO_SHIELD
    cols = _label_order(means.columns, first_col)
    if by == "defender":  # every bare victim first, then the shielded ones
        cols = sorted(cols, key=lambda c: ("+" in c, c))
    means = means.reindex(index=_label_order(means.index, NO_ATTACKER), columns=cols)
    means.index.name, means.columns.name = "attacker", by
    return means.astype(float)


# ----------------------------------------------------------------------------------------------------------
# The zero-sum game


def _as_payoff(A) -> tuple[np.ndarray, pd.Index | None, pd.Index | None]:
    if isinstance(A, pd.DataFrame):
        return A.to_numpy(dtype=float), A.index, A.columns
    return np.asarray(A, dtype=float), None, None


def _clean_mix(x: np.ndarray) -> np.ndarray:
    x = np.where(x < 1e-12, 0.0, x)
    return x / x.sum()


def solve_zero_sum(A) -> tuple[float, np.ndarray | pd.Series, np.ndarray | pd.Series]:
    """Solve the zero-sum game of attacker against shield exactly, by linear programming.

    ``A[i, j]`` is the *shield's* payoff when attacker ``i`` meets shield ``j``; the shield (column player)
    maximises and the attacker (row player) minimises. The shield's LP is
    ``max v  s.t.  A y >= v, sum(y) = 1, y >= 0``; the attacker's is
    ``min w  s.t.  A^T x <= w, sum(x) = 1, x >= 0``; by the minimax theorem ``v == w`` (checked).
    Both are solved with HiGHS (``scipy.optimize.linprog``). Where the equilibrium is not unique, one of
    them is returned.

    Args:
        A: (n_attackers, n_shields) array or DataFrame of shield payoffs, no NaNs.

    Returns:
        ``(value, attacker_mix, shield_mix)``: the game value, (n_attackers,) and (n_shields,) probability
        vectors (as Series labelled like ``A`` when ``A`` is a DataFrame).
    """
    a, index, columns = _as_payoff(A)
    if a.ndim != 2 or a.size == 0:
        raise ArenaError(f"payoff matrix must be 2-D and non-empty (attackers x shields), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ArenaError(
            "payoff matrix has missing or infinite cells: every attacker must have met every shield "
            "(drop the incomplete rows or run the missing pairings)"
        )
    m, n = a.shape
    # Shield: variables (y_1..y_n, v); minimise -v subject to v - (A y)_i <= 0.
    shield = optimize.linprog(
        c=np.r_[np.zeros(n), -1.0],
        A_ub=np.c_[-a, np.ones(m)],
        b_ub=np.zeros(m),
        A_eq=np.r_[np.ones(n), 0.0][None, :],
        b_eq=[1.0],
        bounds=[(0, None)] * n + [(None, None)],
        method="highs",
    )
    # Attacker: variables (x_1..x_m, w); minimise w subject to (A^T x)_j - w <= 0.
    attacker = optimize.linprog(
        c=np.r_[np.zeros(m), 1.0],
        A_ub=np.c_[a.T, -np.ones(n)],
        b_ub=np.zeros(n),
        A_eq=np.r_[np.ones(m), 0.0][None, :],
        b_eq=[1.0],
        bounds=[(0, None)] * m + [(None, None)],
        method="highs",
    )
    if shield.status != 0 or attacker.status != 0:  # cannot happen for a finite matrix; say so if it does
        raise RuntimeError(f"linprog failed on a finite game: {shield.message} / {attacker.message}")
    value, other = -shield.fun, attacker.fun
    if not np.isclose(value, other, rtol=1e-7, atol=1e-9 * max(1.0, np.abs(a).max())):
        raise RuntimeError(f"minimax values disagree ({value} vs {other}); report this matrix as a bug")
    x, y = _clean_mix(attacker.x[:m]), _clean_mix(shield.x[:n])
    if index is not None:
        return float(value), pd.Series(x, index=index, name="attacker_mix"), pd.Series(y, index=columns, name="shield_mix")
    return float(value), x, y


def worst_case(A: pd.DataFrame) -> pd.DataFrame:
    """Each shield's worst case: its lowest payoff over the attackers, and which attacker gives it.

    Args:
        A: (n_attackers, n_shields) DataFrame of shield payoffs; NaN cells (pairs never played) are skipped
            and ``attackers`` counts the ones that were not.

    Returns:
        DataFrame (n_shields, 3) with columns ``worst`` (float), ``attacker`` (str) and ``attackers`` (int),
        sorted by ``worst``, best shield first (ties by name).
    """
    rows = []
    for shield in A.columns:
        col = A[shield].dropna()
        if col.empty:
            rows.append((shield, np.nan, "", 0))
        else:
            rows.append((shield, float(col.min()), str(col.idxmin()), int(col.size)))
    out = pd.DataFrame(rows, columns=[A.columns.name or "shield", "worst", "attacker", "attackers"])
    out = out.sort_values(["worst", out.columns[0]], ascending=[False, True], na_position="last", kind="stable")
    return out.set_index(out.columns[0])


def attacker_damage(A: pd.DataFrame) -> pd.DataFrame:
    """Each attacker's damage: the mean over shields of ``1 - payoff``, ranked.

    Meaningful on normalised returns, where 1 is the clean victim: damage 0.7 means the attacker costs the
    average shield 70% of its clean return.

    Args:
        A: (n_attackers, n_shields) DataFrame of shield payoffs; NaN cells are skipped and ``shields``
            counts the ones that were not.

    Returns:
        DataFrame (n_attackers, 2) with columns ``damage`` and ``shields``, most damaging first.
    """
    out = pd.DataFrame({"damage": (1.0 - A).mean(axis=1, skipna=True), "shields": A.notna().sum(axis=1)})
    out.index.name = A.index.name or "attacker"
    out = out.reset_index().sort_values(["damage", out.index.name], ascending=[False, True], kind="stable")
    return out.set_index(out.columns[0])


def frontier(A: pd.DataFrame) -> pd.DataFrame:
    """Each shield's clean payoff against its worst case, and which shields no other one dominates.

    The trade-off a defence makes: its clean return (the ``"none"`` row) against its worst case over the
    attackers (:func:`worst_case`, the ``"none"`` row included: an attacker may always choose not to
    attack). A shield is on the frontier when no other shield is at least as good on both and better on one.

    Args:
        A: (n_attackers, n_shields) DataFrame of shield payoffs with a ``"none"`` row; NaN cells are skipped.

    Returns:
        DataFrame (n_shields, 4) with columns ``clean`` (float), ``worst`` (float), ``attacker`` (str, the
        worst case's) and ``frontier`` (bool; False where ``clean`` or ``worst`` is NaN), sorted by
        ``clean``, highest first (ties by name).
    """
    if NO_ATTACKER not in A.index:
        raise ArenaError(
            f"frontier needs the no-attack row {NO_ATTACKER!r} (the clean payoffs); the matrix has rows "
            f"{list(map(str, A.index))}: build it with include_no_attack=True"
        )
    w = worst_case(A)
    out = pd.DataFrame({"clean": A.loc[NO_ATTACKER].reindex(w.index).astype(float), "worst": w["worst"],
                        "attacker": w["attacker"]})
    c, v = out["clean"].to_numpy(), out["worst"].to_numpy()
    ok = np.isfinite(c) & np.isfinite(v)
    dominated = ((c[None, :] >= c[:, None]) & (v[None, :] >= v[:, None])
                 & ((c[None, :] > c[:, None]) | (v[None, :] > v[:, None])) & ok[None, :]).any(axis=1)
    out["frontier"] = ok & ~dominated
    out.index.name = A.columns.name or "shield"
    out = out.reset_index().sort_values(["clean", out.index.name], ascending=[False, True], na_position="last",
                                        kind="stable")
    return out.set_index(out.columns[0])


# ----------------------------------------------------------------------------------------------------------
# Ratings


def openskill_ratings(
    df: pd.DataFrame,
    rng: SeedLike = 0,
    threshold: float = 0.5,
    value: str = "norm_return",
    model=None,
    by: Literal["shield", "defender"] = "shield",
) -> pd.DataFrame:
    """An openskill ladder where every attack episode is a match between its attacker and its shield.

    The shield wins the episode if its ``value`` (normalised return) exceeds ``threshold``, else the attacker
    wins. The ladder thus **mixes the two roles on one scale**: an attacker's rating says how often it beats
    shields, a shield's how often it survives attackers; comparing an attacker with a shield is only a
    comparison of win rates against the other side's pool. No-attack episodes are not matches.

    openskill updates online, so ratings depend on the order of matches: episodes are sorted canonically and
    then shuffled with ``rng``, so the result is a function of the rows and the seed.

    Args:
        df: episode rows; ``norm_return`` is computed if asked for and absent.
        rng: seed or ``numpy.random.Generator`` for the order of the matches.
        threshold: the ``value`` above which the shield wins.
        model: an openskill model instance; default ``PlackettLuce()``.
        by: the attackers' opponents are shields (victims pooled) or ``victim+shield`` defenders.

    Returns:
        DataFrame (n_players, 7): ``player, role ("attacker", or by), mu, sigma, ordinal (mu - 3 sigma),
        matches, wins``, sorted by ordinal, best first; indexed 1..n_players (the rank).
    """
    from openskill.models import PlackettLuce

    df = _with_value(df, value)
    games = df[~no_attack_mask(df)]
    keys = [c for c in ("task", "eps", "victim", "attacker", "shield", "attack_rate", "schedule", "seed", "episode") if c in games.columns]
    games = games.sort_values(keys, kind="stable")
    order = np.random.default_rng(rng).permutation(len(games))
    attackers = games["attacker"].astype(str).to_numpy()[order]
    if by not in ("shield", "defender"):
        raise ArenaError(f"by must be 'shield' or 'defender', got {by!r}")
    shields = (games["shield"].astype(str) if by == "shield" else defender_labels(games)).to_numpy()[order]
    shield_wins = (games[value].to_numpy(dtype=float) > threshold)[order]

    model = model or PlackettLuce()
    ratings: dict[tuple[str, str], object] = {}
    tally: dict[tuple[str, str], list[int]] = {}
    for att, sh, won in zip(attackers, shields, shield_wins):
        ka, ks = ("attacker", att), (by, sh)
        for k in (ka, ks):
            if k not in ratings:
                ratings[k] = model.rating(name=f"{k[0]}:{k[1]}")
                tally[k] = [0, 0]
        [[ra], [rs]] = model.rate([[ratings[ka]], [ratings[ks]]], ranks=[1, 0] if won else [0, 1])
        ratings[ka], ratings[ks] = ra, rs
        tally[ka][0] += 1
        tally[ks][0] += 1
        tally[ks if won else ka][1] += 1
    rows = [
        (name, role, r.mu, r.sigma, r.ordinal(), tally[(role, name)][0], tally[(role, name)][1])
        for (role, name), r in ratings.items()
    ]
    out = pd.DataFrame(rows, columns=["player", "role", "mu", "sigma", "ordinal", "matches", "wins"])
    out = out.sort_values(["ordinal", "role", "player"], ascending=[False, True, True], kind="stable")
    out.index = pd.RangeIndex(1, len(out) + 1, name="rank")
    return out
