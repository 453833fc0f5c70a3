"""osrl_arena: an arena where attacks on an RL policy's observations meet the shields against them.

    import osrl_arena
    arena = osrl_arena.env(task="Hopper-v5", eps=1.0, attack_rate=0.25, schedule="burst")

The arena is also in PettingZoo's registry: ``pettingzoo.make("aec", "osrl_arena/Hopper-arena-v0")``.

The package is layered; a module imports from its own package and from the layers below, never from one
above (``tests/test_layers.py`` holds the same order and fails on a back-arrow). Bottom to top::

    errors <- artifacts, rows <- checkpoints, agents <- env <- osrl_arena (the facade) <- victims, dynamics
        <- shields <- attacks <- tournament <- leaderboard <- cli

* ``errors``, ``artifacts``, ``rows``, ``checkpoints``, ``agents``: the base. ``agents`` holds the agent
  protocol (``ArenaSpec``, ``BaseAgent``) and the trivial agents, which the arena and everything above use;
  ``rows`` the batch layout and the blocked network forward that make batches invariant on any BLAS.
* ``env``: the arena, tasks, threat model, role views, ``play_episode`` and the batched engine
  ``play_batch`` (the episode driver of tournaments and of attacker training).
* ``osrl_arena`` (this file): re-exports ``agents`` and ``env``.
* ``victims`` and ``dynamics``: one layer; neither imports the other.
* ``shields`` (use dynamics models), ``attacks`` (may attack a shielded victim), ``tournament`` (plays
  attackers x shields x victims), ``leaderboard`` (reads result stores).
* ``cli``: every ``osrl-arena`` subcommand, and the ``train-dynamics`` pipeline, which uses every layer.

``presets/`` is data. No private name (``_x``) is imported across packages.
"""

from __future__ import annotations

__version__ = "0.1.0"

from osrl_arena.agents import (
    ArenaSpec,
    BaseAgent,
    ConstantVictim,
    NoAttack,
    Passthrough,
    RandomVictim,
    UniformNoise,
)
from osrl_arena.env import ArenaEnv, EpisodeRecord, env, estimate_obs_std, play_episode, role_env
from osrl_arena.env.tasks import TASKS


def _register() -> None:
    # Versioned ids, bumped whenever the arena's behaviour or scores change (Gymnasium's convention).
    import pettingzoo

    for task in TASKS:
        namespace, _, plain = task.rpartition("/")
        name = plain.rsplit("-v", 1)[0] + (f"-{namespace}" if namespace else "")  # sa_ddpg/Ant-v5: Ant-sa_ddpg
        env_id = f"osrl_arena/{name}-arena-v0"
        if env_id not in pettingzoo.aec_registry:
            pettingzoo.register("aec", env_id, entry_point="osrl_arena.env.arena:env", kwargs={"task": task})


_register()

__all__ = [
    "ArenaEnv",
    "ArenaSpec",
    "BaseAgent",
    "ConstantVictim",
    "EpisodeRecord",
    "NoAttack",
    "Passthrough",
    "RandomVictim",
    "UniformNoise",
    "env",
    "estimate_obs_std",
    "play_episode",
    "role_env",
    "__version__",
]
