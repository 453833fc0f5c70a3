"""Short display names for the players of a leaderboard.

The store keeps every player by its full id: a learned attacker or shield as ``learned:policies/NAME.zip``, a
victim by its shipped name or the path of its zip. Figures and the HTML report show them by the name on their
card (``NAME``, the zip's stem), a defender as ``victim + shield``; the Markdown and CSV keep the full ids.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import PurePosixPath

import pandas as pd

from osrl_arena.leaderboard.metrics import NO_SHIELD, defender_labels

LEARNED = "learned:"
ELLIPSIS = "\u2026"


def short_name(player: str) -> str:
    """A player by its card name: ``learned:policies/NAME.zip`` -> ``NAME``, a victim's ``path/NAME.zip`` ->
    ``NAME``; a built-in name (``rs``, ``osrl-drift``, ``zhang2020-ddpg-hopper``) as it is."""
    name = player[len(LEARNED):] if player.startswith(LEARNED) else player
    if name.endswith(".zip"):
        return PurePosixPath(name.replace("\\", "/")).stem
    return name


def defender_name(victim: str, shield: str) -> str:
    """``victim + shield`` by their card names; the bare victim where the shield is ``passthrough``."""
    return short_name(victim) if shield == NO_SHIELD else f"{short_name(victim)} + {short_name(shield)}"


def abbreviate(text: str, limit: int) -> str:
    """``text`` in at most ``limit`` characters, the middle cut out (``br-zhang2020-…-seed1``): the start says
    what kind of player it is and the end which variant, so both stay."""
    if limit < 3:
        raise ValueError(f"limit must be >= 3, got {limit}")
    if len(text) <= limit:
        return text
    head = limit // 2
    tail = limit - 1 - head
    return text[:head] + ELLIPSIS + (text[-tail:] if tail else "")


def display_names(ids: Iterable[str], shown: Iterable[str]) -> dict[str, str]:
    """``{id: shown name}``, where two ids that would show the same name (two zips of one stem in different
    folders) keep their full ids, so that no two players look alike."""
    pairs = list(zip(ids, shown))
    count: dict[str, set[str]] = {}
    for i, s in pairs:
        count.setdefault(s, set()).add(i)
    return {i: (s if len(count[s]) == 1 else i) for i, s in pairs}


def player_names(df: pd.DataFrame) -> dict[str, str]:
    """The shown name of every player id in episode rows: attackers, shields, victims, and defender labels
    (:func:`osrl_arena.leaderboard.metrics.defender_labels`) as ``victim + shield``."""
    pairs = df[["victim", "shield"]].astype(str).drop_duplicates()
    ids = [*map(str, pd.unique(df["attacker"].astype(str))), *pd.unique(pairs["shield"]), *pd.unique(pairs["victim"])]
    shown = [short_name(i) for i in ids]
    ids += list(defender_labels(pairs))
    shown += [defender_name(v, s) for v, s in pairs.itertuples(index=False)]
    unique = dict(zip(ids, shown))  # a bare victim is both a victim and a defender label, shown alike
    return display_names(unique, unique.values())
