"""Transition data for the dynamics models: collection in the arena (clean episodes), episode-level splits.

The paper's recipe (Section 4.2, Algorithm 1 lines 4-5): 100 episodes of the trained victim plus 100
episodes of a uniformly random policy, so the model also sees states the victim never visits.
:func:`paper_dataset` does exactly that; :func:`collect` gathers episodes of any one policy.

Episodes run in lockstep waves of ``n_envs`` arenas through the arena's driver
(:func:`osrl_arena.env.batch.play_batch`), with no attack and no shield: the policy plays as the victim.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from osrl_arena.agents import ArenaSpec, BaseAgent, NoAttack, Passthrough, RandomVictim
from osrl_arena.env.arena import ArenaEnv
from osrl_arena.env.batch import play_batch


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


class _AsExecuted(BaseAgent):
    """A data-collecting ``policy`` as the arena's victim, its actions rounded to the task's action dtype.

    A collector hands ``env.step`` actions of the action space's dtype (float32 for MuJoCo); so this one
    always has, and so the shipped models' data was made. Rounded before the arena takes them, the recorded
    action is exactly the one that ran.
    """

    role = "victim"

    def __init__(self, policy: Any, dtype: np.dtype) -> None:
        super().__init__()
        self.policy, self.dtype = policy, dtype
        self.name = getattr(policy, "name", "") or type(policy).__name__

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        if callable(getattr(self.policy, "setup", None)):
            self.policy.setup(spec)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        if callable(getattr(self.policy, "reset", None)):
            self.policy.reset([int(s) for s in np.atleast_1d(seeds)])

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy.act(obs), dtype=np.float64).astype(self.dtype).astype(np.float64)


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
    """Play ``episodes`` clean episodes of ``policy`` in the arena and record every transition.

    Args:
        task: Gymnasium id.
        policy: any agent with ``act(obs (n, N)) -> (n, M)``; ``setup(spec)`` / ``reset(seeds)`` are called
            where present. The arena clips actions into the action space; the action recorded is the one it ran.
        episodes: number of episodes (>= 1).
        seed: all randomness derives from it: episode ``e`` starts as ``gymnasium.make(task).reset(seed=s_e)``
            and the policy's row RNG is seeded with ``r_e``, both drawn from ``seed``.
        n_envs: episodes played in lockstep at a time (speed and memory only: the data does not depend on it).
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
    arenas = [ArenaEnv(task=task, eps=0.0, max_episode_steps=max_episode_steps) for _ in range(min(n_envs, episodes))]
    agent = _AsExecuted(policy, arenas[0].task_env.action_space.dtype)
    obs_l, act_l, next_l, ep_l, init_l = [], [], [], [], []
    try:
        for start in range(0, episodes, len(arenas)):
            wave = list(range(start, min(start + len(arenas), episodes)))
            overrides = [{"task": int(env_seeds[e]), "victim": int(agent_seeds[e])} for e in wave]
            records = play_batch(
                NoAttack(), Passthrough(), agent, wave, arenas=arenas[: len(wave)], record_trajectory=True,
                seed_overrides=overrides,
            )
            for e, rec in zip(wave, records):
                traj = rec.trajectory
                assert traj is not None
                obs_l.append(traj["true_obs"]), act_l.append(traj["victim_action"]), next_l.append(traj["next_obs"])
                ep_l.append(np.full(rec.length, e)), init_l.append(traj["true_obs"][0])
    finally:
        for arena in arenas:
            arena.close()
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
