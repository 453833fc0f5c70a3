"""Potential-based reward shaping for a learned attacker: Φ(x) = -Q_victim(x, π(x)).

Where every attacked episode of a task lasts its full length (InvertedPendulum under a robust victim), the
attacker's return is the same constant whatever it does early on, and PPO learns nothing. Shaping with a
potential (Ng, Harada & Russell 1999) adds ``F = γ Φ(x') - Φ(x)`` to each step's reward and leaves the optimal
policies of the discounted MDP unchanged; with the victim's own critic as ``-Φ`` the attacker is paid as soon as
it drives the victim into states its critic values less, long before the episode's return shows it. Φ reads
the true observation (the first N features of the attacker's observation) and is 0 at a terminal state; at a
truncation it is the truncated state's own.

:class:`ShapedRole` wraps a single attacker role view (:class:`osrl_arena.env.role.RoleEnv`),
:class:`ShapedBatchRole` the batched one (:class:`osrl_arena.env.batch_role.BatchRoleEnv`, an SB3 ``VecEnv``
that restarts finished rows itself and hands their last observation in ``terminal_observation``). Only
training sees the shaped reward: evaluations play the plain view.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from osrl_arena.errors import ConfigError

#: What a run may shape its attacker's reward with.
SHAPINGS = ("none", "victim-q")


class VictimValue:
    """Φ(x) = -Q(x, π(x)) of a victim with a critic, on a batch of true observations (n, N) -> (n,) float64."""

    def __init__(self, victim: Any) -> None:
        if getattr(victim, "critic", None) is None or getattr(victim, "actor", None) is None:
            raise ConfigError(
                f"shaping 'victim-q' needs the victim's critic Q(x, a), but victim {getattr(victim, 'name', victim)!r} "
                "has none: use shaping 'none', or a victim shipped with its critic (SA_DDPG's DDPG / SA-DDPG agents)"
            )
        self.actor, self.critic = victim.actor, victim.critic

    def __call__(self, x: np.ndarray) -> np.ndarray:
        import torch

        from osrl_arena.rows import blocked

        t = torch.as_tensor(np.ascontiguousarray(x, dtype=np.float32))
        with torch.no_grad():
            q = blocked(self.critic, t, blocked(self.actor, t))
        return -q.reshape(-1).double().numpy()


class ShapedRole(gym.Wrapper):
    """An attacker role view whose reward has ``γ Φ(x') - Φ(x)`` added (see the module docstring)."""

    def __init__(self, env: gym.Env, potential: VictimValue, gamma: float, obs_dim: int) -> None:
        super().__init__(env)
        self.potential, self.gamma, self.obs_dim = potential, float(gamma), int(obs_dim)
        self._phi = 0.0

    def _phi_of(self, obs: np.ndarray) -> float:
        return float(self.potential(np.asarray(obs, dtype=np.float64)[None, : self.obs_dim])[0])

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self._phi = self._phi_of(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi = 0.0 if terminated else self._phi_of(obs)
        shaped = float(reward) + self.gamma * phi - self._phi
        self._phi = phi
        return obs, shaped, terminated, truncated, info


class ShapedBatchRole(VecEnvWrapper):
    """The batched attacker view with the shaped reward (an SB3 ``VecEnvWrapper``; see the module docstring)."""

    def __init__(self, venv: Any, potential: VictimValue, gamma: float, obs_dim: int) -> None:
        super().__init__(venv)
        self.potential, self.gamma, self.obs_dim = potential, float(gamma), int(obs_dim)
        self._phi = np.zeros(venv.num_envs)

    def _phi_of(self, obs: np.ndarray) -> np.ndarray:
        return self.potential(np.asarray(obs, dtype=np.float64)[:, : self.obs_dim])

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._phi = self._phi_of(obs)
        return obs

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        obs, reward, dones, infos = self.venv.step_wait()
        current = self._phi_of(obs)  # a finished row's obs is its next episode's start
        nxt = current.copy()
        for i in np.flatnonzero(dones):
            truncated = bool(infos[i].get("TimeLimit.truncated", False))
            nxt[i] = self._phi_of(np.asarray(infos[i]["terminal_observation"])[None])[0] if truncated else 0.0
        shaped = np.asarray(reward, dtype=np.float64) + self.gamma * nxt - self._phi
        self._phi = current
        return obs, shaped.astype(np.float32), dones, infos


def shape(env: Any, shaping: str, victim: Any, gamma: float, obs_dim: int, batched: bool) -> Any:
    """``env`` (a role view, batched or not) with its reward shaped by ``shaping`` (one of :data:`SHAPINGS`)."""
    if shaping not in SHAPINGS:
        raise ValueError(f"shaping must be one of {', '.join(SHAPINGS)}, got {shaping!r}")
    if shaping == "none":
        return env
    potential = VictimValue(victim)
    return (ShapedBatchRole if batched else ShapedRole)(env, potential, gamma, obs_dim)
