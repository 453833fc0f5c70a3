"""A learned shield: a trained stable-baselines3 policy playing the arena's shield role.

The policy was trained in the shield role view (:func:`osrl_arena.env.role.role_env` with role ``shield``,
``osrl-arena train-shield``) against a pool of attackers. It maps shield observations ``[x~_t (N), its last
output (N), the victim's last action (M), first step (0/1)]`` (2N + M + 1), never the truth, to a correction
``a`` in ``[-1, 1]^N``; the shield's output is ``clip(x~ + eps * a, low, high)``
(:meth:`osrl_arena.agents.ArenaSpec.corrected_obs`, the view's own transform). ``a = 0`` passes ``x~`` on, so
the passthrough defence is one point of the policy's space, and every output it may give is within eps of
the truth's possible places.

It is loaded with :func:`osrl_arena.victims.sb3.load_victim`, which never unpickles (``policy.pth`` through
``torch.load(weights_only=True)``, the network rebuilt from the zip's plain JSON fields and the card). The
card (``role: shield``, written by :func:`osrl_arena.attacks.training.ship_role`) says ``history: k`` when the
policy was trained on the last k shield observations stacked oldest first (supersuit's ``frame_stack_v1``);
the shield keeps that stack per row itself, between :meth:`reset` calls.

::

    shield = make_shield("learned:policies/shield-ddpg-hopper.zip", "zhang2020-ddpg-hopper")
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from osrl_arena.agents import ArenaSpec
from osrl_arena.env.role import PolicyAgent, card_history, check_role_policy
from osrl_arena.errors import ArtifactError

PREFIX = "learned:"


def load_learned_shield(path: str | os.PathLike[str], trust: bool = False, algo: str | None = None) -> "LearnedShield":
    """The :class:`LearnedShield` of a policy's zip (and card), loaded without unpickling.

    Raises:
        ArtifactError: a missing, tampered or corrupt artifact, or a card of another role.
    """
    from osrl_arena.victims.sb3 import load_victim

    policy = load_victim(path, task=None, trust=trust, algo=algo)
    role = policy.card.get("role", "victim" if policy.card else "shield")  # a card without a role is a victim's
    if role != "shield":
        raise ArtifactError(
            f"{policy.path}: a learned shield's card says role 'shield', but this one says {role!r}; ship a shield "
            "with `osrl-arena ship-shield` (a victim or attacker zip does not play the shield role)"
        )
    history = card_history(policy)
    return LearnedShield(policy, history)


def check_shield_policy(policy: Any, history: int, spec: ArenaSpec) -> None:
    """Raise :class:`ArtifactError` unless ``policy`` maps ``history`` stacked shield observations of ``spec``
    to corrections in ``[-1, 1]^N``."""
    n = spec.obs_dim
    inputs = f"x~_t ({n}), last output ({n}), victim's last action ({spec.act_dim}), first step"
    check_role_policy(policy, "a learned shield", "shield", history, spec.task, (spec.shield_obs_dim, inputs),
                      (n, "corrections"))


class LearnedShield(PolicyAgent):
    """A trained shield policy that outputs a correction of x~ (load it with :func:`load_learned_shield`)."""

    role = "shield"

    def setup(self, spec: ArenaSpec) -> None:
        check_shield_policy(self.policy, self.history, spec)
        super().setup(spec)

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        obs = np.asarray(obs, dtype=np.float64)
        a = np.asarray(self.policy.act(self._frames.push(obs)), dtype=np.float64).reshape(obs.shape[0], spec.obs_dim)
        return spec.corrected_obs(obs, np.where(np.isfinite(a), a, 0.0))
