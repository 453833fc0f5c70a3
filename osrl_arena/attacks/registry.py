"""Attackers by name: ``make_attacker(name, victim, **kw)``.

=====================  =====================================================  ===========================
name                   attacker                                               needs
=====================  =====================================================  ===========================
``none``               :class:`osrl_arena.agents.NoAttack`                    --
``uniform``            uniform noise in the eps-ball (clipped to the bounds)  --
``gaussian``           N(0, (eps/2)^2) clipped to the ball and the bounds     --
``fgsm-critic``        :class:`~osrl_arena.attacks.fgsm.FGSM`, ``critic``     victim with a critic
``fgsm-action``        :class:`~osrl_arena.attacks.fgsm.FGSM`, ``action``     victim
``pgd-critic``         :class:`~osrl_arena.attacks.pgd.PGD`, ``critic``       victim with a critic
``pgd-action``         :class:`~osrl_arena.attacks.pgd.PGD`, ``action``       victim
``timed-value``        :class:`~osrl_arena.attacks.timed.TimedAttack`,        victim with a critic;
                       ``value_drop``                                         ``calibrate`` before use
``timed-action``       :class:`~osrl_arena.attacks.timed.TimedAttack`,        victim; ``calibrate``
                       ``action``
``shield-aware``       :class:`~osrl_arena.attacks.shield_aware.ShieldAware`  victim, ``shield=``
``drift-aware``        :class:`~osrl_arena.attacks.drift_aware.DriftAware`:   victim, ``shield=``
                       shield-aware inside every test of a DriftShield
                       (both, against a learned shield: PGD through its
                       policy, :class:`~.through_shield.ThroughShield`)
``sa-critic``          :class:`~osrl_arena.attacks.sa_ddpg.SAPGD`: SA_DDPG's  victim with a critic
                       critic attack (10-step PGD, small start, last iterate)
``mad``                SA_DDPG's maximal-action-difference attack             victim
``rs``                 SA_DDPG's robust Sarsa attack                          victim with a robust-Sarsa
                                                                              critic on its card
``rs-mad``             robust Sarsa + action difference, SA_DDPG's ratio      same
``learned:<path>``     :class:`~osrl_arena.attacks.learned.LearnedAttacker`   an SB3 zip (``algo=`` or a
                       (outputs the perturbation), or, when the card's        card); PA-AD: the victim
                       ``method`` is ``paad``, :class:`~.paad.PAAD`
``mix(A:w,B:w,...)``   :class:`osrl_arena.agents.Mixture`: a pool, one        what its members need
                       member per episode, drawn by weight
=====================  =====================================================  ===========================

Attack modules are imported when an attacker is made (Gymnasium's lazy entry points), so importing this
module does not import torch. Keyword arguments go to the attacker's constructor.
"""

from __future__ import annotations

import difflib
import importlib
from functools import lru_cache
from typing import Any

from osrl_arena.agents import Mixture, is_mixture, parse_mixture
from osrl_arena.errors import ConfigError

# name -> (entry point, fixed keyword arguments, needs a victim)
_REGISTRY: dict[str, tuple[str, dict[str, Any], bool]] = {
    "none": ("osrl_arena.agents:NoAttack", {}, False),
    "uniform": ("osrl_arena.agents:UniformNoise", {"gaussian": False}, False),
    "gaussian": ("osrl_arena.agents:UniformNoise", {"gaussian": True}, False),
    "fgsm-critic": ("osrl_arena.attacks.fgsm:FGSM", {"objective": "critic"}, True),
    "fgsm-action": ("osrl_arena.attacks.fgsm:FGSM", {"objective": "action"}, True),
    "pgd-critic": ("osrl_arena.attacks.pgd:PGD", {"objective": "critic"}, True),
    "pgd-action": ("osrl_arena.attacks.pgd:PGD", {"objective": "action"}, True),
    "timed-value": ("osrl_arena.attacks.timed:TimedAttack", {"criterion": "value_drop"}, True),
    "timed-action": ("osrl_arena.attacks.timed:TimedAttack", {"criterion": "action"}, True),
    "shield-aware": ("osrl_arena.attacks.shield_aware:make_shield_aware", {"variant": "shield-aware"}, True),
    "drift-aware": ("osrl_arena.attacks.shield_aware:make_shield_aware", {"variant": "drift-aware"}, True),
    "sa-critic": ("osrl_arena.attacks.sa_ddpg:SAPGD", {"variant": "sa-critic"}, True),
    "mad": ("osrl_arena.attacks.sa_ddpg:SAPGD", {"variant": "mad"}, True),
    "rs": ("osrl_arena.attacks.sa_ddpg:SAPGD", {"variant": "rs"}, True),
    "rs-mad": ("osrl_arena.attacks.sa_ddpg:SAPGD", {"variant": "rs-mad"}, True),
}
_WRAP_IN_BOUNDS = ("uniform", "gaussian")
#: Attackers made with the match's shield (white-box on the defence).
NEEDS_SHIELD = ("shield-aware", "drift-aware")

ATTACKER_NAMES: tuple[str, ...] = (*_REGISTRY, "learned:<path>", "mix(NAME:WEIGHT,...)")


def _load(entry_point: str) -> Any:
    module, _, attr = entry_point.partition(":")
    return getattr(importlib.import_module(module), attr)


def make_attacker(name: str, victim: Any = None, **kw: Any) -> Any:
    """Make the attacker registered as ``name`` (table in the module docstring).

    Raises:
        ConfigError (a ValueError): unknown name (with the closest names), missing victim or shield,
            unknown or fixed keyword argument.
    """
    if is_mixture(name):
        if set(kw) - {"shield"}:
            raise ConfigError(f"an attacker mixture takes only shield= (for its shield-aware members), got {sorted(kw)}")
        members = parse_mixture(name)
        return Mixture([make_attacker(n, victim, **(kw if n in NEEDS_SHIELD else {})) for n, _ in members],
                       [w for _, w in members], name=name.strip())
    if name.startswith("learned:"):
        path = name[len("learned:") :]
        if not path:
            raise ConfigError("a learned attacker needs a path: 'learned:path/to/attacker.zip'")
        from osrl_arena.attacks.learned import load_learned

        try:
            return load_learned(path, victim, **kw)
        except TypeError as err:
            raise ConfigError(f"attacker 'learned': bad options {sorted(kw)} (accepted: trust, algo): {err}") from err
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, ATTACKER_NAMES, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise ConfigError(f"unknown attacker {name!r}: expected one of {', '.join(ATTACKER_NAMES)}.{hint}")
    entry_point, fixed, needs_victim = _REGISTRY[name]
    clash = sorted(set(fixed) & set(kw))
    if clash:
        raise ConfigError(f"attacker {name!r} fixes {', '.join(clash)}; pick another name instead of passing it")
    if name in NEEDS_SHIELD and kw.get("shield") is None:
        raise ConfigError(f"attacker {name!r} needs the shield it adapts to: make_attacker({name!r}, victim, shield=shield)")
    cls = _load(entry_point)
    try:
        if needs_victim:
            if victim is None:
                raise ConfigError(f"attacker {name!r} is white-box and needs the victim: make_attacker({name!r}, victim)")
            agent = cls(victim, **fixed, **kw)
        else:
            agent = cls(**fixed, **kw)
    except TypeError as err:
        raise ConfigError(f"attacker {name!r}: bad options {sorted(kw)}: {err}") from err
    if name in _WRAP_IN_BOUNDS:
        from osrl_arena.attacks.common import InBounds

        agent = InBounds(agent)
    return agent


#: Clean states a strategically-timed attacker's threshold is calibrated on, and their seed. Fixed (not the
#: episode's seed), so a match gives the same numbers from ``osrl-arena play`` and from a tournament.
TIMED_CALIBRATION_STATES = 4000
TIMED_CALIBRATION_SEED = 2**20


@lru_cache(maxsize=16)
def _clean_states(victim: Any, task: str, max_episode_steps: int) -> Any:
    from osrl_arena.attacks.timed import collect_clean_states

    return collect_clean_states(
        victim, task, TIMED_CALIBRATION_STATES, seed=TIMED_CALIBRATION_SEED, max_episode_steps=max_episode_steps or None
    )


def needs_shield(attacker_name: str) -> bool:
    """Is the attacker (or a member of the pool) white-box on the defence, made with the match's shield?"""
    if is_mixture(attacker_name):
        return any(n in NEEDS_SHIELD for n, _ in parse_mixture(attacker_name))
    return attacker_name in NEEDS_SHIELD


def make_opponents(attacker_name: str, shield_name: str, victim: Any, victim_name: str, spec: Any) -> tuple[Any, Any]:
    """The ``(attacker, shield)`` of a match, set up for the arena ``spec``: the shield-aware and drift-aware
    attackers get the shield they adapt to, and a timed attacker is calibrated on clean states of the victim."""
    from osrl_arena.shields.presets import make_shield

    shield = make_shield(shield_name, victim_name)
    attacker = make_attacker(attacker_name, victim, **({"shield": shield} if needs_shield(attacker_name) else {}))
    for agent in (shield, attacker):
        agent.setup(spec)
    calibrate_timed(attacker, victim, spec)
    return attacker, shield


def calibrate_timed(attacker: Any, victim: Any, spec: Any) -> None:
    """Calibrate a strategically-timed attacker (or the timed members of a pool) on clean states of ``victim``,
    unless it has a threshold already; the same fixed states wherever a match is played."""
    for member in attacker.members if isinstance(attacker, Mixture) else [attacker]:
        if callable(getattr(member, "calibrate", None)) and getattr(member, "threshold", 0) is None:
            member.calibrate(_clean_states(victim, spec.task, spec.max_episode_steps), seed=TIMED_CALIBRATION_SEED)
