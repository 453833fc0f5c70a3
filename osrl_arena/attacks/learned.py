"""A learned attacker: a trained stable-baselines3 policy playing the arena's attacker role.

The policy maps attacker observations ``[x_t (N), t/T, budget left, allowed]`` (N + 3) to actions in
``[-1, 1]^N`` (the role view's spaces). It is loaded with :func:`osrl_arena.victims.sb3.load_victim`, which
never unpickles: ``policy.pth`` goes through ``torch.load(weights_only=True)`` and the network is rebuilt
from the zip's plain JSON fields (and a card ``STEM.json`` next to the zip, if any). Any algorithm that
loader supports works (PPO, A2C, SAC, TD3, DDPG); the action is the deterministic one (SB3's
``predict(obs, deterministic=True)``: the Gaussian mean for PPO/A2C), unless the card says ``act: sample``
(a PPO policy selected sampling by a best-response scan, :mod:`osrl_arena.attacks.scan`): then it samples
from the Gaussian (its ``log_std``), each row from its own generator seeded by ``reset``, so the same seeds
give the same episodes.

As every attacker here, its output is zero where the schedule does not allow attacking and keeps
``x + eps * a`` inside the eps-ball and the bounds (:func:`osrl_arena.attacks.common.finalize`).

A zip without a card needs ``algo=...`` (or ``trust=True``), as for victims. A card that names a ``task``
must say ``role: "attacker"`` (as :func:`osrl_arena.attacks.training.ship_role` writes it): otherwise
the loader checks the policy's shapes against the task's own spaces (N, M), which an attacker policy
(N + 3, N) does not have; :meth:`LearnedAttacker.setup` checks them against the arena.

A card's ``history: k`` (default 1) says the policy was trained on the last k attacker observations,
stacked oldest first as supersuit's ``frame_stack_v1`` does in :func:`osrl_arena.env.role.role_env`
(zeros before the episode's first step). The attacker keeps that stack per row itself, between
:meth:`reset` calls; it assumes one :meth:`act` call per step, as the arena and the tournament make.

A card's ``method`` says what the policy outputs: ``rl`` (the default) the perturbation itself, ``paad`` a
direction in the victim's action space that PA-AD's gradient actor turns into the perturbation
(:mod:`osrl_arena.attacks.paad`). :func:`load_learned` reads it and makes the right attacker, so
``make_attacker("learned:PATH", victim)`` plays either kind.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.attacks.common import ball_box, finalize, split_attacker_obs
from osrl_arena.env.role import PolicyAgent, card_history, check_role_policy
from osrl_arena.errors import ArtifactError, ConfigError


#: What a learned attacker's policy outputs (the card's ``method``): the perturbation, or PA-AD's direction.
METHODS = ("rl", "paad")
#: How it acts (the card's ``act``, default ``mean``): on the Gaussian policy's mean, or sampling from it.
ACTS = ("mean", "sample")


def load_policy(path: str | os.PathLike[str], trust: bool = False, algo: str | None = None) -> tuple[Any, int, str]:
    """``(policy, history, method)`` of a learned attacker's zip (and card), loaded without unpickling."""
    from osrl_arena.victims.sb3 import load_victim

    policy = load_victim(path, task=None, trust=trust, algo=algo)
    history = card_history(policy)
    method = policy.card.get("method", "rl")
    if method not in METHODS:
        raise ArtifactError(f"{policy.path}: the card's method must be one of {', '.join(METHODS)}, got {method!r}")
    return policy, history, method


def check_policy(policy: Any, history: int, method: str, spec: ArenaSpec) -> None:
    """Raise :class:`ArtifactError` unless ``policy`` maps ``history`` stacked attacker observations of ``spec``
    to ``[-1, 1]^N`` (``rl``) or ``[-1, 1]^M`` (``paad``)."""
    out = (spec.obs_dim, "perturbations") if method == "rl" else (spec.act_dim, "directions in the victim's action space")
    check_role_policy(policy, "a PA-AD attacker" if method == "paad" else "an attacker", "attacker", history, spec.task,
                      (spec.attacker_obs_dim, f"x_t ({spec.obs_dim}), t/T, budget left, allowed"), out)


def load_learned(path: str | os.PathLike[str], victim: Any = None, trust: bool = False, algo: str | None = None) -> BaseAgent:
    """The attacker of a learned policy's zip: :class:`LearnedAttacker`, or :class:`~osrl_arena.attacks.paad.PAAD`
    (which needs the ``victim`` it attacks) when the card's ``method`` is ``paad``."""
    policy, history, method = load_policy(path, trust=trust, algo=algo)
    if method == "paad":
        from osrl_arena.attacks.paad import PAAD

        if victim is None:
            raise ConfigError(f"{policy.path} is a PA-AD director, white-box on the victim: make_attacker('learned:{path}', victim)")
        steps = policy.card.get("paad_steps", 10)
        return PAAD(victim, director=policy, history=history, steps=steps)
    attacker = LearnedAttacker(policy, history)
    act = policy.card.get("act", "mean")
    if act not in ACTS:
        raise ArtifactError(f"{policy.path}: the card's act must be one of {', '.join(ACTS)}, got {act!r}")
    if act == "sample":
        attacker.noise_std = policy_std(policy.path)
    return attacker


def policy_std(path: str | os.PathLike[str]) -> np.ndarray:
    """The per-dimension std of a Gaussian PPO policy's zip (``exp(log_std)`` of its tensors; nothing unpickled)."""
    from pathlib import Path

    from osrl_arena.victims.sb3 import read_artifact

    log_std = read_artifact(Path(path)).state.get("log_std")
    if log_std is None:
        raise ArtifactError(f"{path} holds no log_std: it is not a Gaussian PPO policy, so it cannot act by sampling")
    return np.exp(log_std.detach().cpu().numpy().astype(np.float64))


class LearnedAttacker(PolicyAgent):
    """A trained attacker policy that outputs the perturbation (load it with :func:`load_learned`).

    It acts on the policy's mean. With ``noise_std`` set (the Gaussian's per-dimension std, as a best-response
    scan evaluates a policy both ways: :mod:`osrl_arena.attacks.scan`) it samples instead, each row from its own
    generator (seeded by ``reset``)."""

    role = "attacker"
    noise_std: np.ndarray | None = None

    def setup(self, spec: ArenaSpec) -> None:
        check_policy(self.policy, self.history, "rl", spec)
        super().setup(spec)

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        policy_in = self._frames.push(obs)
        a = np.asarray(self.policy.act(policy_in), dtype=np.float64).reshape(x.shape)
        if self.noise_std is not None:
            z = np.stack([rng.standard_normal(x.shape[-1]) for rng in self.rngs]).reshape(x.shape)
            a = np.clip(a + self.noise_std * z, -1.0, 1.0)  # SB3 clips a sampled action to the action space
        a = np.where(np.isfinite(a), a, 0.0)
        a[~allowed] = 0.0
        lo, hi = ball_box(np.nan_to_num(x), spec)
        return finalize(np.clip(a, lo, hi), x, spec)
