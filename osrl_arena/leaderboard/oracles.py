"""Learned best responses judged as oracles: did each one beat the fixed attacks against its own defence?

A best response is trained against one defence (its card's ``victim`` and ``shield``, at its card's ``eps``). A
worst case is only as strong as the attackers behind it, so the field counts a learned attacker that does not do
better than the strongest fixed attack against its own defence as a *failed oracle*, not as the defence's success
(ATLA, PA-AD: their optimal attacks sit at or below their heuristic ones). :func:`oracle_verdicts` reads that off
the rows: per (task, eps) and learned attacker with a card, its mean return against its own defence beside the
strongest fixed (not learned) attack's against the same defence; failed when it is not strictly lower, or when
its card's own evaluation has it no better than uniform noise on the same episodes (``beats_uniform``: the
stores do not always play ``uniform`` against every defence).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from osrl_arena.artifacts import policies_dir
from osrl_arena.leaderboard.names import LEARNED, defender_name, short_name
from osrl_arena.leaderboard.paper_table import mean_ci

#: The columns of :func:`oracle_verdicts`.
COLUMNS = ("task", "eps", "eps_unit", "attacker", "defender", "timesteps", "own", "own_lo", "own_hi", "own_n",
           "fixed", "fixed_mean", "fixed_lo", "fixed_hi", "beats_uniform", "failed")


def is_learned(attacker: str) -> bool:
    """Whether an attacker id names a learned policy, alone or inside a mixture."""
    return LEARNED in str(attacker)


def attacker_card(attacker: str) -> dict[str, Any] | None:
    """The card of a learned attacker id ``learned:PATH.zip`` (``PATH.json`` beside it, else the shipped card of
    that name in :func:`policies_dir`); None for a fixed attacker, a mixture or an unreadable card. Only JSON is
    read: no model is loaded."""
    if not str(attacker).startswith(LEARNED) or "(" in str(attacker):
        return None
    path = Path(str(attacker)[len(LEARNED):]).with_suffix(".json")
    for candidate in (path, policies_dir() / path.name):
        try:
            card = json.loads(candidate.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(card, dict) and card.get("role", "attacker") == "attacker":
            return card
    return None


def _shield_matches(card_shield: str, shield: str, shield_id: str) -> bool:
    """A card's shield id (``osrl-drift-v1``, ``learned:shield-X``) against a row's shield and shield id."""
    return card_shield in (shield, shield_id) or short_name(card_shield) == short_name(shield)


def oracle_verdicts(df: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, eps, learned attacker) whose card names a defence that the rows play at the card's
    eps: ``own`` (mean return against that defence, with its 95% bootstrap CI and episodes), ``fixed`` (the fixed
    attacker with the lowest mean against the same defence, by card name) with its mean and CI, ``beats_uniform``
    (the card's evaluation: below uniform noise on the card's episodes; None where the card does not say), and
    ``failed``: True when the learned attacker's mean is not strictly below the fixed attack's, or the card has it
    no better than uniform noise. Attackers without a card, or whose defence or fixed attacks the rows lack, get
    no row."""
    out = []
    shield_ids = df["shield_id"] if "shield_id" in df.columns else df["shield"]
    df = df.assign(_shield_id=shield_ids.astype(str))
    if "eps_unit" not in df.columns:  # a store from before eps units
        df = df.assign(eps_unit="raw")
    for (task, eps, unit), g in df.groupby(["task", "eps", "eps_unit"], sort=True):
        for attacker in sorted(a for a in g["attacker"].unique() if is_learned(a)):
            card = attacker_card(attacker)
            if card is None or card.get("victim") is None or card.get("eps") is None:
                continue
            if not np.isclose(float(card["eps"]), float(eps)) or card.get("eps_unit", unit) != unit:
                continue
            mine = g[(g["victim"].map(short_name) == short_name(str(card["victim"])))
                     & np.array([_shield_matches(str(card.get("shield", "")), s, i)
                                 for s, i in zip(g["shield"], g["_shield_id"])], dtype=bool)]
            if mine.empty:
                continue
            by_attacker = {a: r["return"].to_numpy(dtype=float) for a, r in mine.groupby("attacker")}
            fixed = {a: x for a, x in by_attacker.items() if a != "none" and not is_learned(a)}
            if attacker not in by_attacker or not fixed:
                continue
            strongest = min(fixed, key=lambda a: (float(np.mean(fixed[a])), a))
            own, ref = by_attacker[attacker], fixed[strongest]
            noise = (card.get("evaluation") or {}).get("beats_uniform")
            noise = None if noise is None else bool(noise)
            failed = bool(np.mean(own) >= np.mean(ref)) or noise is False
            out.append((task, float(eps), unit, attacker, defender_name(mine["victim"].iloc[0], mine["shield"].iloc[0]),
                        card.get("timesteps"), float(np.mean(own)), *mean_ci(own), len(own), short_name(strongest),
                        float(np.mean(ref)), *mean_ci(ref), noise, failed))
    return pd.DataFrame(out, columns=list(COLUMNS))


def failed_defenders(verdicts: pd.DataFrame) -> dict[tuple[str, float, str], bool]:
    """Per (task, eps, defender) with at least one own best response: True when every one of them failed as an
    oracle, so that its worst case rests on the fixed attacks alone."""
    return {k: bool(g["failed"].all()) for k, g in verdicts.groupby(["task", "eps", "defender"], sort=True)}
