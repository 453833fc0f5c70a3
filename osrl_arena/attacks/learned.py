"""A learned attacker: a trained stable-baselines3 policy playing the arena's attacker role.

The policy maps attacker observations ``[x_t (N), t/T, budget left, allowed]`` (N + 3) to actions in
``[-1, 1]^N`` (the role view's spaces). It is loaded with :func:`osrl_arena.victims.sb3.load_victim`, which
never unpickles: ``policy.pth`` goes through ``torch.load(weights_only=True)`` and the network is rebuilt
from the zip's plain JSON fields (and a card ``STEM.json`` next to the zip, if any). Any algorithm that
loader supports works (PPO, A2C, SAC, TD3, DDPG); the action is the deterministic one (SB3's
``predict(obs, deterministic=True)``: the Gaussian mean for PPO/A2C).

As every attacker here, its output is zero where the schedule does not allow attacking and keeps
``x + eps * a`` inside the eps-ball and the bounds (:func:`osrl_arena.attacks.common.finalize`).

A zip without a card needs ``algo=...`` (or ``trust=True``), as for victims. A card must not name a
``task``: the loader would check the policy's shapes against the task's own spaces (N, M), which an
attacker policy (N + 3, N) does not have; :meth:`LearnedAttacker.setup` checks them against the arena.
"""

from __future__ import annotations

import os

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

    def setup(self, spec: ArenaSpec) -> None:
        p = self.policy
        if (p.obs_dim, p.act_dim) != (spec.attacker_obs_dim, spec.obs_dim):
            raise ArtifactError(
                f"{self.path}: an attacker for {spec.task} maps observations ({spec.attacker_obs_dim},) = "
                f"[x_t ({spec.obs_dim}), t/T, budget left, allowed] to actions ({spec.obs_dim},), but this policy "
                f"maps ({p.obs_dim},) to ({p.act_dim},); train it on the arena's attacker role view of {spec.task}"
            )
        if not (np.allclose(p.act_low, -1.0) and np.allclose(p.act_high, 1.0)):
            raise ArtifactError(
                f"{self.path}: an attacker's actions live in [-1, 1]^N, but this policy's action bounds are "
                f"[{p.act_low}, {p.act_high}]; train it on the arena's attacker role view"
            )
        super().setup(spec)

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        a = np.asarray(self.policy.act(np.asarray(obs, dtype=np.float64)), dtype=np.float64).reshape(x.shape)
        a = np.where(np.isfinite(a), a, 0.0)
        a[~allowed] = 0.0
        lo, hi = ball_box(np.nan_to_num(x), spec)
        return finalize(np.clip(a, lo, hi), x, spec)

    def __repr__(self) -> str:
        return f"LearnedAttacker({str(self.path)!r}, sha256={self.policy.sha256[:12]}...)"
