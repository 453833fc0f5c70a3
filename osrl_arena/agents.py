"""The one interface of attackers, shields and victims, the trivial built-in agents, and :class:`Mixture` (a
mixed strategy of one role: one member per episode, ``mix(NAME:WEIGHT,...)``).

Agents live outside the environment (PettingZoo's convention). Every agent acts on a batch: observations
of shape ``(n_envs, dim)`` in, actions of shape ``(n_envs, dim)`` out, so a tournament can step many
environments in lockstep with one call per role. The AEC environment steps one env, i.e. a batch of 1.

An agent has four methods, and a fifth for the batched role view::

    agent.setup(spec)      # once, with the arena's ArenaSpec (task, spaces, eps, bounds)
    agent.reset(seeds)     # at the start of episodes: one seed per env row; each row its own RNG
    agent.act(obs)         # (n_envs, obs_dim) float array -> (n_envs, act_dim) float array
    agent.observe(info)    # optional: what happened after the victim's turn (true obs, attacked, ...)
    agent.reset_rows(rows, seeds)  # new episodes in some rows only, the others going on

A shield with ``reads_attacked = True`` is an *oracle*, a diagnostic rather than a defence: before each of its
acts every driver calls ``agent.observe_attacked(flags)`` with the arena's attacked flag of each batch row
(whether the attacker changed this step's observation).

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

import re
from dataclasses import dataclass
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from osrl_arena.errors import ConfigError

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

    def corrected_obs(self, shield_obs: np.ndarray, correction: np.ndarray) -> np.ndarray:
        """A shield's output when it acts by correction (the shield role view, a learned shield):
        ``clip(x~ + eps * clip(a, -1, 1), low, high)``, which always reaches the truth (within eps of x~)."""
        a = np.clip(correction, -1.0, 1.0)
        return np.minimum(np.maximum(self.perturbed_obs(shield_obs) + self.eps * a, self.low), self.high)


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

    def reset_rows(self, rows: Sequence[int], seeds: Sequence[int]) -> None:
        """Start new episodes in ``rows`` only, the other rows' episodes going on (the batched role view's
        auto-reset, :class:`osrl_arena.env.batch_role.BatchRoleEnv`): each row's RNG seeded with its seed and its
        memory left as :meth:`reset` leaves a row, so the row then plays exactly as after ``reset``.

        An agent whose ``reset`` clears more than the RNGs extends this too, clearing the same state of the
        given rows; one that does not is refused here rather than left with another episode's memory.
        """
        owner = {name: next(c for c in type(self).__mro__ if name in c.__dict__) for name in ("reset", "reset_rows")}
        if not issubclass(owner["reset_rows"], owner["reset"]):
            raise ConfigError(
                f"{type(self).__name__} keeps per-episode state (its reset(seeds) clears more than the RNGs) but has "
                "no reset_rows(rows, seeds) clearing the same state of some rows: it can play in the one-episode "
                "role view (rows=1), not in the batched one; define reset_rows"
            )
        if len(rows) != len(seeds):
            raise ValueError(f"reset_rows needs one seed per row, got {len(rows)} rows and {len(seeds)} seeds")
        for row, seed in zip(rows, seeds):
            if not 0 <= int(row) < len(self.rngs):
                raise IndexError(f"{type(self).__name__} was reset for {len(self.rngs)} rows; no row {row}")
            self.rngs[int(row)] = np.random.default_rng(int(seed))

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


# ------------------------------------------------------------------------------------------- mixtures

#: Second word of each row's member-draw RNG seed (keeps the draw apart from the members' own RNGs).
MIX_STREAM = 0x4D1C
_MIX = re.compile(r"^mix\((.*)\)$")


def parse_mixture(spec: str) -> list[tuple[str, float]]:
    """``"mix(a:0.7,b:0.3)"`` -> ``[("a", 0.7), ("b", 0.3)]``; weights positive and finite, names distinct.

    A member's name may hold colons itself (``learned:policies/x.zip:0.5``): the weight is after the last.
    The weights need not sum to 1: they are normalised.
    """
    m = _MIX.match(spec.strip())
    hint = 'write it as "mix(NAME:WEIGHT,NAME:WEIGHT,...)", e.g. "mix(osrl-paper-v2:0.7,passthrough:0.3)"'
    if not m or not m.group(1).strip():
        raise ConfigError(f"mixture {spec!r}: {hint}")
    out: list[tuple[str, float]] = []
    for part in m.group(1).split(","):
        name, sep, weight = part.strip().rpartition(":")
        try:
            w = float(weight)
        except ValueError:
            w = float("nan")
        if not sep or not name or not np.isfinite(w) or w <= 0:
            raise ConfigError(f"mixture {spec!r}: member {part.strip()!r} needs a positive weight; {hint}")
        if name.startswith("mix("):
            raise ConfigError(f"mixture {spec!r}: a member cannot be a mixture itself")
        out.append((name, w))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"mixture {spec!r}: a member appears twice; add up its weights instead")
    return out


def is_mixture(name: str) -> bool:
    """Does ``name`` spell a mixture, ``mix(...)``?"""
    return name.strip().startswith("mix(")


def mixture_spec(weights: dict[str, float], digits: int = 6) -> str:
    """The ``mix(...)`` string of ``{name: weight}`` (members of weight 0 left out), weights rounded."""
    parts = [f"{name}:{round(float(w), digits):g}" for name, w in weights.items() if round(float(w), digits) > 0]
    if not parts:
        raise ConfigError(f"a mixture needs a member of positive weight, got {weights}")
    return "mix(" + ",".join(parts) + ")"


class Mixture(BaseAgent):
    """A mixed strategy of one role: each episode plays one member, drawn with probability ``weights``.

    A zero-sum game's equilibrium is a mixture, and a best response to it (the next policy of a PSRO loop)
    must train against the mixture, not one of its members: ``make_shield("mix(osrl-paper-v2:0.7,
    passthrough:0.3)", victim)`` is a mixed defence, ``make_attacker("mix(rs:0.5,learned:a.zip:0.5)",
    victim)`` a pool of attackers.

    Episode ``e`` (its seed ``s`` for this role) plays member ``j`` with probability ``weights[j]``, drawn
    from ``np.random.default_rng([s, MIX_STREAM])``: the same seed always gives the same member, whatever
    the other rows of the batch are. Every member acts on the whole batch (each keeps its per-row state and
    RNG for every row) and the mixture returns, row by row, the output of the row's own member. A row
    therefore plays exactly as its member would play it alone; the price is that every member computes
    every row.
    """

    def __init__(self, members: Sequence[Any], weights: Sequence[float], name: str = "") -> None:
        super().__init__()
        w = np.asarray(weights, dtype=np.float64)
        if len(members) == 0 or w.shape != (len(members),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ConfigError(
                f"Mixture needs one non-negative weight per member with a positive sum, got {len(members)} "
                f"members and weights {list(weights)}"
            )
        roles = sorted({getattr(m, "role", "") for m in members})
        if len(roles) != 1 or roles[0] not in ROLES:
            raise ConfigError(f"a Mixture's members must all play one role of {', '.join(ROLES)}, got roles {roles}")
        self.role = roles[0]
        self.members = list(members)
        self.weights = w / w.sum()
        self.name = name or mixture_spec({getattr(m, "name", str(i)): x for i, (m, x) in enumerate(zip(members, self.weights))})
        self.chosen = np.zeros(0, dtype=np.int64)  # each row's member (its index), set by reset
        self._observers = [m for m in self.members if type(m).observe is not BaseAgent.observe]

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        for m in self.members:
            m.setup(spec)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        rows = [int(seeds)] if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
        self.chosen = self._draw(rows)
        for m in self.members:
            m.reset(seeds)

    def reset_rows(self, rows: Sequence[int], seeds: Sequence[int]) -> None:
        super().reset_rows(rows, seeds)
        self.chosen[np.asarray(rows, dtype=np.int64)] = self._draw([int(s) for s in seeds])
        for m in self.members:
            m.reset_rows(rows, seeds)

    def _draw(self, seeds: Sequence[int]) -> np.ndarray:
        """The member of each row, from its seed (see the class docstring)."""
        cdf = np.cumsum(self.weights)
        draws = [np.random.default_rng([s & (2**63 - 1), MIX_STREAM]).random() for s in seeds]
        return np.minimum(np.searchsorted(cdf, draws, side="right"), len(self.members) - 1)

    def observe(self, info: dict[str, Any]) -> None:
        for m in self._observers:
            m.observe(info)

    @property
    def reads_attack_rate(self) -> bool:
        """Whether a member reads ``spec.attack_rate`` (a timed attack without its own target rate)."""
        return any(getattr(m, "reads_attack_rate", False) for m in self.members)

    @property
    def reads_attacked(self) -> bool:
        """Whether a member is an oracle shield (told the arena's attacked flags before each act)."""
        return any(getattr(m, "reads_attacked", False) for m in self.members)

    def observe_attacked(self, attacked: np.ndarray) -> None:
        for m in self.members:
            if getattr(m, "reads_attacked", False):
                m.observe_attacked(attacked)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if len(self.chosen) != obs.shape[0]:
            raise RuntimeError(
                f"Mixture was reset for {len(self.chosen)} rows but got a batch of {obs.shape[0]}; "
                "call reset(seeds) with one seed per row"
            )
        outs = [np.asarray(m.act(obs), dtype=np.float64) for m in self.members]
        out = outs[0].copy()
        for j in range(1, len(outs)):
            rows = self.chosen == j
            out[rows] = outs[j][rows]
        return out
