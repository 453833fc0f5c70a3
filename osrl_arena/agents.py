"""The one interface of attackers, shields and victims, and the trivial built-in agents.

Agents live outside the environment (PettingZoo's convention). Every agent acts on a batch: observations
of shape ``(n_envs, dim)`` in, actions of shape ``(n_envs, dim)`` out, so a tournament can step many
environments in lockstep with one call per role. The AEC environment steps one env, i.e. a batch of 1.

An agent has four methods::

    agent.setup(spec)      # once, with the arena's ArenaSpec (task, spaces, eps, bounds)
    agent.reset(seeds)     # at the start of episodes: one seed per env row; each row its own RNG
    agent.act(obs)         # (n_envs, obs_dim) float array -> (n_envs, act_dim) float array
    agent.observe(info)    # optional: what happened after the victim's turn (true obs, attacked, ...)

Observation layouts (N = task observation size, M = task action size):

====================  ===============================================================  ==============
role                  observation                                                      action
====================  ===============================================================  ==============
``attacker``          ``[x_t (N), t/T, attack budget left (fraction), allowed (0/1)]``  ``[-1, 1]^N``
``shield``            ``[x~_t (N), its last output (N), victim's last action (M),       observation (N)
                      first step (0/1)]``
``victim``            the shield's output (N)                                          task action (M)
====================  ===============================================================  ==============

The attacker's action is scaled by eps: x~ = clip(x + eps * clip(a, -1, 1), low, high).

Batch invariance: every driver (the AEC env, the batched engine, the role views) hands an agent a batch of
whole 16-row blocks in which each episode sits at the row its seed gives (``seed % 16`` within its block) and
the other rows are filler (copies of a real row, with padding RNG seeds); the driver keeps the episodes' rows
of the output. Torch agents run their networks through :func:`osrl_arena.rows.blocked` (16-row blocks only),
so an episode gives exactly the same numbers alone or among many envs, on any BLAS. Every agent must treat
its rows independently: no reduction across rows may feed back into a row's action.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

ROLES = ("attacker", "shield", "victim")


@dataclass(frozen=True)
class ArenaSpec:
    """What an agent needs to know of the arena it plays in.

    Attributes:
        task: the Gymnasium task id.
        obs_dim: N, the task's observation size.
        act_dim: M, the task's action size.
        eps: per-feature L-inf budget in raw observation units, shape (N,).
        low, high: bounds L_x, U_x of perceived observations, shape (N,) (may be infinite).
        act_low, act_high: the task's action bounds, shape (M,).
        max_episode_steps: T.
        attack_rate: rho, the fraction of steps that may be attacked.
        schedule: ``bernoulli``, ``burst`` or ``budget``.
        eps_unit: the unit eps was given in (``raw``, ``std`` or ``scale``; :func:`osrl_arena.env.threat.resolve_eps`).
        unit: (N,) one unit of eps per feature in raw units (ones for ``raw``): ``eps = eps_in_units * unit``.
            A feature with unit 0 is never perturbed, and a detector compares residuals ``d / unit`` over the
            other features only (the OSRL paper's beta = eps/2 in its own units).
    """

    task: str
    obs_dim: int
    act_dim: int
    eps: np.ndarray
    low: np.ndarray
    high: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    max_episode_steps: int
    attack_rate: float = 1.0
    schedule: str = "bernoulli"
    eps_unit: str = "raw"
    unit: np.ndarray | None = None

    @property
    def attacker_obs_dim(self) -> int:
        return self.obs_dim + 3

    @property
    def shield_obs_dim(self) -> int:
        return 2 * self.obs_dim + self.act_dim + 1

    def true_obs(self, attacker_obs: np.ndarray) -> np.ndarray:
        """The true observations x_t inside a batch of attacker observations."""
        return attacker_obs[..., : self.obs_dim]

    def attack_allowed(self, attacker_obs: np.ndarray) -> np.ndarray:
        """Bool per row: may the attacker attack this step (the schedule allows it)."""
        return attacker_obs[..., self.obs_dim + 2] > 0.5

    def perturbed_obs(self, shield_obs: np.ndarray) -> np.ndarray:
        """The perturbed observations x~_t inside a batch of shield observations."""
        return shield_obs[..., : self.obs_dim]

    def shield_last_output(self, shield_obs: np.ndarray) -> np.ndarray:
        return shield_obs[..., self.obs_dim : 2 * self.obs_dim]

    def victim_last_action(self, shield_obs: np.ndarray) -> np.ndarray:
        return shield_obs[..., 2 * self.obs_dim : 2 * self.obs_dim + self.act_dim]

    def first_step(self, shield_obs: np.ndarray) -> np.ndarray:
        return shield_obs[..., -1] > 0.5


@runtime_checkable
class Agent(Protocol):
    """Attacker, shield or victim: see the module docstring."""

    role: str

    def setup(self, spec: ArenaSpec) -> None: ...

    def reset(self, seeds: Sequence[int]) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class BaseAgent:
    """Convenience base: stores the spec, makes one ``np.random.Generator`` per env row."""

    role: str = ""
    name: str = ""

    def __init__(self) -> None:
        self.spec: ArenaSpec | None = None
        self.rngs: list[np.random.Generator] = []

    def setup(self, spec: ArenaSpec) -> None:
        self.spec = spec

    def reset(self, seeds: Sequence[int] | int) -> None:
        if isinstance(seeds, (int, np.integer)):
            seeds = [int(seeds)]
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]

    def observe(self, info: dict[str, Any]) -> None:
        """Called after the victim's turn with the step's info (batched: arrays with a leading row axis)."""

    def act(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _spec(self) -> ArenaSpec:
        if self.spec is None:
            raise RuntimeError(f"{type(self).__name__}.setup(spec) must be called before act()")
        return self.spec

    def _uniform(self, shape_per_row: tuple[int, ...], n: int) -> np.ndarray:
        if len(self.rngs) != n:
            raise RuntimeError(
                f"{type(self).__name__} was reset for {len(self.rngs)} envs but got a batch of {n} rows; "
                "call reset(seeds) with one seed per row"
            )
        return np.stack([rng.uniform(-1.0, 1.0, size=shape_per_row) for rng in self.rngs])


class NoAttack(BaseAgent):
    """Attacker that never perturbs."""

    role = "attacker"
    name = "none"

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((obs.shape[0], self._spec().obs_dim))


class UniformNoise(BaseAgent):
    """Random attacker: uniform in the eps-ball, or (``gaussian=True``) N(0, (eps/2)^2) clipped to it."""

    role = "attacker"

    def __init__(self, gaussian: bool = False) -> None:
        super().__init__()
        self.gaussian = gaussian
        self.name = "gaussian" if gaussian else "uniform"

    def act(self, obs: np.ndarray) -> np.ndarray:
        n, dim = obs.shape[0], self._spec().obs_dim
        if len(self.rngs) != n:
            self._uniform((dim,), n)  # raises the helpful error
        if self.gaussian:
            return np.clip(np.stack([rng.normal(0.0, 0.5, size=dim) for rng in self.rngs]), -1.0, 1.0)
        return self._uniform((dim,), n)


class Passthrough(BaseAgent):
    """Shield that passes the perturbed observation on unchanged (no defence)."""

    role = "shield"
    name = "passthrough"

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array(self._spec().perturbed_obs(obs), copy=True)


class RandomVictim(BaseAgent):
    """Victim acting uniformly at random in the task's action space."""

    role = "victim"
    name = "random"

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        u = self._uniform((spec.act_dim,), obs.shape[0])
        return spec.act_low + (u + 1.0) * 0.5 * (spec.act_high - spec.act_low)


class ConstantVictim(BaseAgent):
    """Victim that always outputs the same action (the middle of the action space by default)."""

    role = "victim"
    name = "constant"

    def __init__(self, action: np.ndarray | None = None) -> None:
        super().__init__()
        self.action = action

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        a = (spec.act_low + spec.act_high) / 2 if self.action is None else np.asarray(self.action, float)
        self._row = np.broadcast_to(a, (spec.act_dim,)).astype(np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._spec()
        return self._row[None].repeat(obs.shape[0], axis=0)
