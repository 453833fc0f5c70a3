"""A learned attacker: a trained stable-baselines3 policy playing the arena's attacker role.

The policy maps attacker observations ``[x_t (N), t/T, budget left, allowed]`` (N + 3) to actions in
``[-1, 1]^N`` (the role view's spaces). It is loaded with :func:`osrl_arena.victims.sb3.load_victim`, which
never unpickles: ``policy.pth`` goes through ``torch.load(weights_only=True)`` and the network is rebuilt
from the zip's plain JSON fields (and a card ``STEM.json`` next to the zip, if any). Any algorithm that
loader supports works (PPO, A2C, SAC, TD3, DDPG); the action is the deterministic one (SB3's
``predict(obs, deterministic=True)``: the Gaussian mean for PPO/A2C).

As every attacker here, its output is zero where the schedule does not allow attacking and keeps
``x + eps * a`` inside the eps-ball and the bounds (:func:`osrl_arena.attacks.common.finalize`).

A zip without a card needs ``algo=...`` (or ``trust=True``), as for victims. A card that names a ``task``
must say ``role: "attacker"`` (as :func:`osrl_arena.attacks.training.ship_attacker` writes it): otherwise
the loader checks the policy's shapes against the task's own spaces (N, M), which an attacker policy
(N + 3, N) does not have; :meth:`LearnedAttacker.setup` checks them against the arena.

A card's ``history: k`` (default 1) says the policy was trained on the last k attacker observations,
stacked oldest first as supersuit's ``frame_stack_v1`` does in :func:`osrl_arena.env.role.role_env`
(zeros before the episode's first step). The attacker keeps that stack per row itself, between
:meth:`reset` calls; it assumes one :meth:`act` call per step, as the arena and the tournament make.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.attacks.common import ball_box, finalize, split_attacker_obs
from osrl_arena.errors import ArtifactError


class LearnedAttacker(BaseAgent):
    """``LearnedAttacker(path, trust=False, algo=None)``: a trained attacker policy, loaded safely."""

    role = "attacker"

    def __init__(self, path: str | os.PathLike[str], trust: bool = False, algo: str | None = None) -> None:
        super().__init__()
        from osrl_arena.victims.sb3 import load_victim

        self.policy = load_victim(path, task=None, trust=trust, algo=algo)
        self.path = self.policy.path
        self.name = f"learned:{self.policy.name}"
        history = self.policy.card.get("history", 1)
        if not isinstance(history, int) or history < 1:
            raise ArtifactError(f"{self.path}: the card's history must be an integer >= 1, got {history!r}")
        self.history = history
        self._stack: np.ndarray | None = None

    def setup(self, spec: ArenaSpec) -> None:
        p = self.policy
        k = self.history
        if (p.obs_dim, p.act_dim) != (k * spec.attacker_obs_dim, spec.obs_dim):
            stacked = f" x {k} stacked steps" if k > 1 else ""
            raise ArtifactError(
                f"{self.path}: an attacker for {spec.task} maps observations ({k * spec.attacker_obs_dim},) = "
                f"[x_t ({spec.obs_dim}), t/T, budget left, allowed]{stacked} to actions ({spec.obs_dim},), but "
                f"this policy maps ({p.obs_dim},) to ({p.act_dim},); train it on the arena's attacker role view "
                f"of {spec.task}"
            )
        if not (np.allclose(p.act_low, -1.0) and np.allclose(p.act_high, 1.0)):
            raise ArtifactError(
                f"{self.path}: an attacker's actions live in [-1, 1]^N, but this policy's action bounds are "
                f"[{p.act_low}, {p.act_high}]; train it on the arena's attacker role view"
            )
        super().setup(spec)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        self._stack = None  # a fresh stack of zeros at the episode's first act

    def _stacked(self, obs: np.ndarray) -> np.ndarray:
        """The last ``history`` attacker observations per row, oldest first (supersuit's layout)."""
        if self.history == 1:
            return obs
        n, d = obs.shape
        if self._stack is None:
            self._stack = np.zeros((n, self.history * d))
        elif self._stack.shape[0] != n:
            raise RuntimeError(
                f"{type(self).__name__} stacks {self.history} steps per row: it was reset for "
                f"{self._stack.shape[0]} rows but got {n}; call reset(seeds) with one seed per row"
            )
        self._stack[:, :-d] = self._stack[:, d:]
        self._stack[:, -d:] = obs
        return self._stack

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        policy_in = self._stacked(np.asarray(obs, dtype=np.float64))
        a = np.asarray(self.policy.act(policy_in), dtype=np.float64).reshape(x.shape)
        a = np.where(np.isfinite(a), a, 0.0)
        a[~allowed] = 0.0
        lo, hi = ball_box(np.nan_to_num(x), spec)
        return finalize(np.clip(a, lo, hi), x, spec)

    def __repr__(self) -> str:
        return f"LearnedAttacker({str(self.path)!r}, sha256={self.policy.sha256[:12]}...)"
