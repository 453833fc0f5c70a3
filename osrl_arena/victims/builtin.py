"""A victim by name, the built-in ones included: ``random-<task>`` and ``constant-<task>``.

Used by the commands that take ``--victim`` (``play``, ``train-dynamics``); anything else goes to
:func:`osrl_arena.victims.load_victim` (a shipped name or an SB3 zip path).
"""

from __future__ import annotations

from typing import Any

from osrl_arena.agents import ConstantVictim, RandomVictim
from osrl_arena.env.tasks import TASKS
from osrl_arena.errors import ConfigError

BUILTIN_VICTIMS = {"random": RandomVictim, "constant": ConstantVictim}


def resolve_victim(name: str, task: str | None = None) -> tuple[Any, str]:
    """The victim agent and its task. Built-ins: ``random-<task>``, ``constant-<task>``."""
    prefix, _, rest = name.partition("-")
    if prefix in BUILTIN_VICTIMS and rest in TASKS:
        return BUILTIN_VICTIMS[prefix](), rest
    try:
        from osrl_arena.victims import load_victim  # imported late: stable-baselines3 only when needed
    except ImportError as err:
        raise ConfigError(
            f"cannot load victim {name!r}: osrl_arena.victims.load_victim is not available ({err}); "
            f"built-in victims are random-<task> and constant-<task>, e.g. random-InvertedPendulum-v5"
        ) from err
    victim = load_victim(name, task) if task else load_victim(name)
    found = getattr(victim, "task", None) or (getattr(victim, "card", None) or {}).get("task")
    if found and task and found != task:
        raise ConfigError(f"victim {name!r} plays {found}, but --task {task} was given; drop --task")
    task = found or task
    if not task:
        raise ConfigError(f"victim {name!r} does not say which task it plays; pass --task")
    return victim, task
