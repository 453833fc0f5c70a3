"""Victims: stable-baselines3 policies as differentiable actors (+ critics), their training and cards.

``from osrl_arena.victims import load_victim`` and the other names below are imported lazily (on first
use), so that importing ``osrl_arena.victims.training`` or the CLI does not build what it does not need.

=====================  ======================================================================
name                   what
=====================  ======================================================================
``load_victim``        any SB3 DDPG/TD3/SAC/PPO/A2C zip (or a shipped name) -> ``SB3Victim``, no unpickling
``resolve_victim``     a name -> ``(victim, task)``, the built-ins ``random-<task>``, ``constant-<task>`` too
``SB3Victim``          the victim agent: ``actor``, ``critic``, ``value``, ``card``, ``sha256``
``ship_victim``        slimmed zip + card in ``policies/``, natural return measured
``evaluate_victim``    natural returns over seeded episodes (reproduces the card)
``policies_dir``       where shipped victims live (``$OSRL_ARENA_POLICIES`` or ``policies/``)
``import_victim``      a released SA_DDPG / DeepRL state dict -> ``policies/NAME.model`` + card
``import_ppo_victim``  a released PPO-family agent (WocaR-PPO, SA-PPO, ATLA; MLP or LSTM) -> the same, read with
                       an allowlist of inert globals (:mod:`osrl_arena.victims.ppo_family`)
``load_sarsa_critic``  the robust-Sarsa Q named on a victim's card (for the ``rs`` attacks)
``train_sarsa``        train (or resume) such a critic (``osrl-arena train-sarsa``)
=====================  ======================================================================
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from osrl_arena.victims.builtin import BUILTIN_VICTIMS, resolve_victim
    from osrl_arena.victims.deeprl import import_victim, load_sarsa_critic
    from osrl_arena.victims.ppo_family import import_ppo_victim
    from osrl_arena.victims.sarsa import train_sarsa
    from osrl_arena.victims.sb3 import (
        ALGOS,
        SB3Actor,
        SB3Critic,
        SB3Value,
        SB3Victim,
        card_matches,
        evaluate_victim,
        load_victim,
        natural_returns,
        policies_dir,
        ship_victim,
        shipped_victims,
    )

_LAZY = {
    "BUILTIN_VICTIMS": "osrl_arena.victims.builtin",
    "resolve_victim": "osrl_arena.victims.builtin",
    "import_victim": "osrl_arena.victims.deeprl",
    "load_sarsa_critic": "osrl_arena.victims.deeprl",
    "import_ppo_victim": "osrl_arena.victims.ppo_family",
    "train_sarsa": "osrl_arena.victims.sarsa",
}
_LAZY |= {
    name: "osrl_arena.victims.sb3"
    for name in (
        "ALGOS",
        "SB3Actor",
        "SB3Critic",
        "SB3Value",
        "SB3Victim",
        "card_matches",
        "evaluate_victim",
        "load_victim",
        "natural_returns",
        "policies_dir",
        "ship_victim",
        "shipped_victims",
    )
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'osrl_arena.victims' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_LAZY))
