"""Transition data for the dynamics models: collection with a plain Gymnasium env, episode-level splits.

The paper's recipe (Section 4.2, Algorithm 1 lines 4-5): 100 episodes of the trained victim plus 100
episodes of a uniformly random policy, so the model also sees states the victim never visits.
:func:`paper_dataset` does exactly that; :func:`collect` gathers episodes of any one policy.

Episodes run in lockstep waves of ``n_envs`` environments, so a policy is called once per step with a batch
of ``n_envs`` rows (the agent interface of :mod:`osrl_arena.agents`). Rows whose episode has ended keep
being fed their last observation and their actions are ignored: a row-seeded agent such as
:class:`~osrl_arena.agents.RandomVictim` needs a constant batch size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from osrl_arena.agents import ArenaSpec, RandomVictim
from osrl_arena.env.tasks import TASKS
from osrl_arena.errors import ArenaActionError


@dataclass(frozen=True)
class Transitions:
    """Transitions ``(x_{t-1}, a_{t-1}) -> x_t`` of whole episodes, stored in time order.

    Attributes:
        obs: x_{t-1}, shape (K, N).
        act: a_{t-1} as executed (clipped into the action space), shape (K, M).
        next_obs: x_t, shape (K, N).
        episode: episode index of each transition, shape (K,), values 0..E-1, non-decreasing.
        initial_obs: the first observation of each episode, shape (E, N).
        source: the name of the policy that played each episode, shape (E,) (e.g. ``"victim"``, ``"random"``).
    """

    obs: np.ndarray
    act: np.ndarray
    next_obs: np.ndarray
    episode: np.ndarray
    initial_obs: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        k = self.obs.shape[0]
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise ValueError(f"obs and next_obs must both be (K, N), got {self.obs.shape} and {self.next_obs.shape}")
        if self.act.ndim != 2 or self.act.shape[0] != k or self.episode.shape != (k,):
            raise ValueError(
                f"act must be (K, M) and episode (K,) with K={k}, got {self.act.shape} and {self.episode.shape}"
            )
        if self.initial_obs.ndim != 2 or self.initial_obs.shape[1] != self.obs.shape[1]:
            raise ValueError(f"initial_obs must be (E, N={self.obs.shape[1]}), got {self.initial_obs.shape}")
        if self.source.shape != (self.initial_obs.shape[0],):
            raise ValueError(f"source must be (E,)=({self.initial_obs.shape[0]},), got {self.source.shape}")
        if k and (np.any(np.diff(self.episode) < 0) or self.episode[-1] >= self.initial_obs.shape[0]):
            raise ValueError("episode ids must be non-decreasing and < E (transitions stored episode by episode)")

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    @property
    def n_episodes(self) -> int:
        return int(self.initial_obs.shape[0])

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def select(self, episodes: Sequence[int] | np.ndarray) -> "Transitions":
        """The given episodes (in the given order), renumbered 0..len(episodes)-1."""
        episodes = np.asarray(episodes, dtype=np.int64)
        parts = [np.flatnonzero(self.episode == e) for e in episodes]
        idx = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        new_ids = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)]) if parts else idx
        return Transitions(
            self.obs[idx], self.act[idx], self.next_obs[idx], new_ids.astype(np.int64),
            self.initial_obs[episodes], self.source[episodes],
        )


def concat(*parts: Transitions) -> Transitions:
    """One :class:`Transitions` of all the episodes of ``parts``, renumbered in order."""
    if not parts:
        raise ValueError("concat needs at least one Transitions")
    offsets = np.cumsum([0] + [p.n_episodes for p in parts[:-1]])
    return Transitions(
        np.concatenate([p.obs for p in parts]),
        np.concatenate([p.act for p in parts]),
        np.concatenate([p.next_obs for p in parts]),
        np.concatenate([p.episode + o for p, o in zip(parts, offsets)]).astype(np.int64),
        np.concatenate([p.initial_obs for p in parts]),
        np.concatenate([p.source for p in parts]),
    )


def split_episodes(
    data: Transitions, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0
) -> tuple[Transitions, Transitions, Transitions]:
    """Train / validation / test split by whole episodes (no episode is cut in two).

    Stratified by ``source`` so each split holds victim and random episodes in the same proportion. Every
    split gets at least one episode of each source that has at least three.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise ValueError(f"fractions must be three non-negative numbers summing to 1, got {fractions}")
    rng = np.random.default_rng(seed)
    splits: list[list[int]] = [[], [], []]
    for src in sorted(set(data.source.tolist())):
        eps = rng.permutation(np.flatnonzero(data.source == src))
        n = len(eps)
        n_val = int(round(fractions[1] * n))
        n_test = int(round(fractions[2] * n))
        if n >= 3:
            n_val, n_test = max(n_val, 1 if fractions[1] > 0 else 0), max(n_test, 1 if fractions[2] > 0 else 0)
        n_train = n - n_val - n_test
        splits[0] += eps[:n_train].tolist()
        splits[1] += eps[n_train : n_train + n_val].tolist()
        splits[2] += eps[n_train + n_val :].tolist()
    return tuple(data.select(sorted(s)) for s in splits)  # type: ignore[return-value]


def spec_for_env(
    env: gym.Env, task: str, eps: float | np.ndarray | None = None, unit: np.ndarray | None = None
) -> ArenaSpec:
    """An :class:`ArenaSpec` for a plain Gymnasium env (the arena builds its own; this one is for collection
    and the shields' small closed loop). ``eps`` defaults to the task's small paper eps (0 if unknown); with
    ``unit`` (a victim card's ``obs_scale``) it is in those units (``eps_unit="scale"``)."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
        raise ValueError(
            f"{task}: expected Box observation and action spaces, got {obs_space} and {act_space}; "
            "osrl_arena handles continuous-control tasks only"
        )
    n, m = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    if eps is None:
        eps = TASKS[task].small_eps if task in TASKS else 0.0
    t_max = env.spec.max_episode_steps if env.spec is not None and env.spec.max_episode_steps else 1000
    units = None if unit is None else np.broadcast_to(np.asarray(unit, dtype=np.float64), (n,)).copy()
    eps_arr = np.broadcast_to(np.asarray(eps, dtype=np.float64), (n,)).copy()
    return ArenaSpec(
        task=task, obs_dim=n, act_dim=m,
        eps=eps_arr if units is None else eps_arr * units,
        eps_unit="raw" if units is None else "scale", unit=units,
        low=obs_space.low.astype(np.float64).reshape(n), high=obs_space.high.astype(np.float64).reshape(n),
        act_low=act_space.low.astype(np.float64).reshape(m), act_high=act_space.high.astype(np.float64).reshape(m),
        max_episode_steps=int(t_max),
    )


def setup_agent(agent: Any, spec: ArenaSpec, seeds: Sequence[int]) -> None:
    """Call ``setup(spec)`` and ``reset(seeds)`` where the agent has them (a bare policy may not)."""
    if callable(getattr(agent, "setup", None)):
        agent.setup(spec)
    if callable(getattr(agent, "reset", None)):
        agent.reset([int(s) for s in seeds])


def checked_action(agent: Any, action: Any, n: int, spec: ArenaSpec) -> np.ndarray:
    """The agent's action as an (n, M) float array clipped into the action space, or ArenaActionError."""
    name = getattr(agent, "name", "") or type(agent).__name__
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (n, spec.act_dim):
        raise ArenaActionError(
            f"victim {name!r} returned actions of shape {a.shape}, expected ({n}, {spec.act_dim}) for a batch "
            f"of {n} observations of {spec.task}; act(obs (n, N)) must return (n, M)"
        )
    if not np.all(np.isfinite(a)):
        raise ArenaActionError(f"victim {name!r} returned non-finite actions (NaN or inf) on {spec.task}")
    return np.clip(a, spec.act_low, spec.act_high)


def collect(
    task: str,
    policy: Any,
    episodes: int,
    seed: int,
    *,
    n_envs: int = 10,
    source: str = "victim",
    max_episode_steps: int | None = None,
) -> Transitions:
    """Play ``episodes`` episodes of ``policy`` on ``gymnasium.make(task)`` and record every transition.

    Args:
        task: Gymnasium id.
        policy: any agent with ``act(obs (n, N)) -> (n, M)``; ``setup(spec)`` / ``reset(seeds)`` are called
            where present. Actions are clipped into the action space; the clipped action is recorded.
        episodes: number of episodes (>= 1).
        seed: all randomness (env resets, the policy's row seeds) derives from it.
        n_envs: episodes played in lockstep per wave. Part of the data's identity: changing it changes which
            seeds play together, hence a seeded random policy's actions.
        source: label stored per episode (``Transitions.source``).
        max_episode_steps: override the task's time limit (tests use short episodes).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    env_ss, agent_ss = np.random.SeedSequence(seed).spawn(2)
    env_seeds = env_ss.generate_state(episodes).astype(np.int64)
    agent_seeds = agent_ss.generate_state(episodes).astype(np.int64)
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    envs = [gym.make(task, **kwargs) for _ in range(min(n_envs, episodes))]
    spec = spec_for_env(envs[0], task)
    obs_l, act_l, next_l, ep_l, init_l = [], [], [], [], []
    try:
        for start in range(0, episodes, len(envs)):
            wave = list(range(start, min(start + len(envs), episodes)))
            # A full-size batch every wave: see the module docstring.
            rows = len(envs)
            seeds = [int(agent_seeds[e]) for e in wave] + [0] * (rows - len(wave))
            setup_agent(policy, spec, seeds)
            obs = np.zeros((rows, spec.obs_dim))
            for r, e in enumerate(wave):
                obs[r] = np.asarray(envs[r].reset(seed=int(env_seeds[e]))[0], dtype=np.float64).reshape(-1)
                init_l.append(obs[r].copy())
            alive = np.zeros(rows, dtype=bool)
            alive[: len(wave)] = True
            per_row: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in range(rows)]
            while alive.any():
                act = checked_action(policy, policy.act(obs.copy()), rows, spec)
                for r in np.flatnonzero(alive):
                    nxt, _, terminated, truncated, _ = envs[r].step(act[r].astype(envs[r].action_space.dtype))
                    nxt = np.asarray(nxt, dtype=np.float64).reshape(-1)
                    per_row[r].append((obs[r].copy(), act[r].copy(), nxt))
                    obs[r] = nxt
                    if terminated or truncated:
                        alive[r] = False
            for r, e in enumerate(wave):
                o, a, x = (np.stack(c) for c in zip(*per_row[r]))
                obs_l.append(o), act_l.append(a), next_l.append(x), ep_l.append(np.full(len(o), e))
    finally:
        for env in envs:
            env.close()
    return Transitions(
        np.concatenate(obs_l), np.concatenate(act_l), np.concatenate(next_l),
        np.concatenate(ep_l).astype(np.int64), np.stack(init_l), np.array([source] * episodes),
    )


def paper_dataset(
    task: str, victim: Any, episodes: int = 100, random_episodes: int | None = None, seed: int = 0, **kwargs: Any
) -> Transitions:
    """The paper's data: ``episodes`` of the victim, then ``random_episodes`` (default: as many) of a
    uniformly random policy (Algorithm 1, lines 4-5). ``kwargs`` go to :func:`collect`."""
    random_episodes = episodes if random_episodes is None else random_episodes
    s_victim, s_random = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))
    parts = [collect(task, victim, episodes, s_victim, source="victim", **kwargs)]
    if random_episodes > 0:
        parts.append(collect(task, RandomVictim(), random_episodes, s_random, source="random", **kwargs))
    return concat(*parts)
