"""Attacks on a victim's observations, one per module, all behind the attacker interface of
:mod:`osrl_arena.agents` and batched over ``(n_envs, obs_dim)``.

=====================  =========================================================================
module                 attack
=====================  =========================================================================
``fgsm``               one signed-gradient step (critic or action objective)
``pgd``                projected signed-gradient ascent, random start, best iterate kept
``timed``              strategically-timed attack: fire only where the damage is largest
``shield_aware``       PGD inside the OSRL shield's beta-ball, so the shield never fires
``drift_aware``        shield-aware inside every test of a drift shield
``sa_ddpg``            SA_DDPG's own attacks: sa-critic, mad, rs, rs-mad
``learned``            a trained SB3 attacker policy, loaded without unpickling
``paad``               PA-AD: a learned director picks a direction in action space, PGD follows it
``registry``           ``make_attacker(name, victim, **kw)``
``common``             shared objective, geometry, float-exact repair, projected ascent
=====================  =========================================================================

Attack classes are imported on first use, so ``import osrl_arena.attacks`` does not import torch.
"""

from __future__ import annotations

from typing import Any

from osrl_arena.attacks.registry import ATTACKER_NAMES, make_attacker

_LAZY = {
    "FGSM": "osrl_arena.attacks.fgsm",
    "PGD": "osrl_arena.attacks.pgd",
    "TimedAttack": "osrl_arena.attacks.timed",
    "collect_clean_states": "osrl_arena.attacks.timed",
    "ShieldAware": "osrl_arena.attacks.shield_aware",
    "InBounds": "osrl_arena.attacks.common",
    "LearnedAttacker": "osrl_arena.attacks.learned",
    "PAAD": "osrl_arena.attacks.paad",
}

__all__ = ["ATTACKER_NAMES", "make_attacker", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'osrl_arena.attacks' has no attribute {name!r}")
