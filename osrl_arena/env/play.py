"""Playing one seeded match of attacker, shield and victim through the AEC arena, and the batch layout every
driver gives the agents (:class:`Layout`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from osrl_arena.agents import ROLES, BaseAgent
from osrl_arena.env.arena import ArenaEnv
from osrl_arena.errors import ArenaActionError
from osrl_arena.rows import BLOCK, layout, layout_seeds, live_blocks, spread


class Layout:
    """Where a set of episodes sits in the agents' batches (:func:`osrl_arena.rows.layout`): episode ``seed``
    at a row ``= seed (mod 16)``, the rest filler, so a row's numbers never depend on the rows beside it."""

    def __init__(self, seeds: Sequence[int]) -> None:
        self.rows, self.n_rows = layout(seeds)
        self._live: np.ndarray | None = None

    def finished(self, done: np.ndarray) -> None:
        """Mark the episodes with ``done`` (bool per episode) finished: from now on the agents' networks skip the
        blocks that hold no live episode (:func:`osrl_arena.rows.live_blocks`); those rows' actions are zeros."""
        live = np.zeros(self.n_rows // BLOCK, dtype=bool)
        live[self.rows[~np.asarray(done, dtype=bool)] // BLOCK] = True
        self._live = live

    def seeds(self, role_seeds: Sequence[int]) -> list[int]:
        """One RNG seed per batch row (filler rows get padding seeds)."""
        return layout_seeds(role_seeds, self.rows, self.n_rows)

    def batch(self, values: np.ndarray) -> np.ndarray:
        """Per-episode ``values`` (n, ...) as a batch (n_rows, ...)."""
        return spread(values, self.rows, self.n_rows)

    def act(self, agent: Any, obs: np.ndarray) -> np.ndarray:
        """``agent.act`` on the episodes' observations (n, d); its actions of the episodes' rows."""
        with live_blocks(self.n_rows, self._live):
            out = np.asarray(agent.act(self.batch(obs)))
        if out.ndim < 1 or out.shape[0] != self.n_rows:
            who = getattr(agent, "role", "") or type(agent).__name__
            raise ArenaActionError(
                f"{who} agent {getattr(agent, 'name', '') or type(agent).__name__!r} returned actions of shape "
                f"{out.shape} for a batch of {self.n_rows} rows; act(obs) must return one action per row of obs"
            )
        return out[self.rows]

    def tell_attacked(self, agent: Any, attacked: np.ndarray) -> None:
        """Hand an oracle shield (``agent.reads_attacked``, a diagnostic) the arena's attacked flags of this step
        (n,), as a batch, before its act; other agents are not told."""
        if getattr(agent, "reads_attacked", False):
            agent.observe_attacked(self.batch(np.asarray(attacked, dtype=bool)))

    def observe(self, observers: Sequence[Any], info: dict[str, np.ndarray]) -> None:
        """Hand the episodes' step info (each value (n, ...)) to the agents that observe."""
        if observers:
            batched = {k: self.batch(np.asarray(v)) for k, v in info.items()}
            for agent in observers:
                agent.observe(batched)


#: What a recorded trajectory holds, each an array of shape (T, ...).
TRAJECTORY_KEYS = (
    "true_obs", "perturbed_obs", "shielded_obs", "victim_action", "reward", "attacked", "detected", "next_obs",
)


def record_step(traj: dict[str, list], info: dict[str, Any], reward: float) -> None:
    """Append one step (the victim's info and reward) to a trajectory being recorded."""
    for k in TRAJECTORY_KEYS:
        traj[k].append(reward if k == "reward" else info[k])


def role_seeds(seed: int) -> dict[str, int]:
    """The seeds of one episode: the env's and one per agent, all derived from the episode seed.

    The batched engine (:func:`osrl_arena.env.batch.play_batch`) uses the same derivation, so an episode gives
    the same result played alone through the AEC env or among many in lockstep.
    """
    children = np.random.SeedSequence(int(seed)).spawn(1 + len(ROLES))
    names = ("env", *ROLES)
    return {name: int(c.generate_state(1)[0]) for name, c in zip(names, children)}


#: What :func:`episode_seeds` lets a caller set: the arena's and each agent's seed, and ``task``, the seed the
#: Gymnasium task itself is reset with (by default derived from the arena's).
SEED_KEYS = ("env", *ROLES, "task")


def episode_seeds(seed: int, overrides: Mapping[str, int] | None = None) -> dict[str, int]:
    """:func:`role_seeds` of ``seed`` with ``overrides`` (keys of :data:`SEED_KEYS`) put in their place.

    For replaying a seeding scheme other than the arena's: e.g. ``{"task": s}`` starts the episode where
    ``gymnasium.make(task).reset(seed=s)`` does, and ``{"victim": r}`` seeds the victim's row RNG with ``r``.
    """
    seeds = role_seeds(seed)
    if overrides:
        unknown = sorted(set(overrides) - set(SEED_KEYS))
        if unknown:
            raise ValueError(f"seed overrides: unknown keys {unknown}; expected some of {list(SEED_KEYS)}")
        seeds.update({k: int(v) for k, v in overrides.items()})
    return seeds


def reset_arena(arena: ArenaEnv, seeds: Mapping[str, int]) -> None:
    """Reset ``arena`` for an episode with :func:`episode_seeds` ``seeds``."""
    task_seed = seeds.get("task")
    arena.reset(seed=seeds["env"], options=None if task_seed is None else {"task_seed": task_seed})


@dataclass
class EpisodeRecord:
    """The outcome of one episode. ``trajectory`` (optional) maps names to arrays of shape (T, ...)."""

    task: str
    seed: int
    return_: float
    length: int
    attacked_steps: int
    detections: int
    terminated: bool
    #: Steps both attacked and detected (the shield's true positives); ``detections`` counts every step on
    #: which the shield changed the observation, attacked or not.
    detected_attacked: int = 0
    trajectory: dict[str, np.ndarray] | None = field(default=None, repr=False)


def _overrides_observe(agent: Any) -> bool:
    return hasattr(agent, "observe") and getattr(type(agent), "observe", None) is not BaseAgent.observe


def play_episode(
    attacker: Any,
    shield: Any,
    victim: Any,
    seed: int = 0,
    env: ArenaEnv | None = None,
    record_trajectory: bool = False,
    seed_overrides: Mapping[str, int] | None = None,
    **env_kwargs: Any,
) -> EpisodeRecord:
    """Play one episode and return its record.

    Args:
        attacker, shield, victim: agents (see :mod:`osrl_arena.agents`); they act on batches of one row.
        seed: the episode seed; the env and every agent are seeded from it (:func:`role_seeds`).
        env: an arena to reuse (faster); otherwise one is made from ``env_kwargs`` (task, eps, ...).
        record_trajectory: keep the true, perturbed and shielded observations, actions and rewards.
        seed_overrides: seeds to use instead of those derived from ``seed`` (:func:`episode_seeds`).
    """
    arena = env if env is not None else ArenaEnv(**env_kwargs)
    seeds = episode_seeds(seed, seed_overrides)
    rows = Layout([seed])
    agents = {"attacker": attacker, "shield": shield, "victim": victim}
    for role, agent in agents.items():
        if getattr(agent, "spec", None) is not arena.spec:
            agent.setup(arena.spec)
        agent.reset(rows.seeds([seeds[role]]))
    observers = [a for a in agents.values() if _overrides_observe(a)]
    reset_arena(arena, seeds)
    total, attacked, detected, length, terminated, true_pos = 0.0, 0, 0, 0, False, 0
    traj: dict[str, list] = {k: [] for k in TRAJECTORY_KEYS}
    while True:
        role = arena.agent_selection
        if arena.terminations[role] or arena.truncations[role]:
            break
        obs = arena.observe(role)
        if role == "shield":
            rows.tell_attacked(shield, np.array([arena.attacked]))
        action = rows.act(agents[role], obs[None])[0]
        arena.step(action)
        if role == "victim":
            info = arena.infos["victim"]
            r = arena.rewards["victim"]
            total += r
            length += 1
            attacked += info["attacked"]
            detected += info["detected"]
            true_pos += info["attacked"] and info["detected"]
            rows.observe(observers, {k: np.asarray(v)[None] for k, v in info.items()})
            if record_trajectory:
                record_step(traj, info, r)
            terminated = arena.terminations["victim"]
    if env is None:
        arena.close()
    return EpisodeRecord(
        task=arena.spec.task,
        seed=int(seed),
        return_=float(total),
        length=length,
        attacked_steps=int(attacked),
        detections=int(detected),
        terminated=bool(terminated),
        detected_attacked=int(true_pos),
        trajectory={k: np.asarray(v) for k, v in traj.items()} if record_trajectory else None,
    )


def estimate_obs_std(victim: Any, task: str, episodes: int = 10, seed: int = 0) -> np.ndarray:
    """Per-feature standard deviation of the observations of the clean ``victim`` on ``task``.

    For ``eps_unit="std"`` (SA-DDPG reports eps in these units).
    """
    from osrl_arena.agents import NoAttack, Passthrough

    arena = ArenaEnv(task=task, eps=0.0)
    states = []
    for i in range(episodes):
        rec = play_episode(NoAttack(), Passthrough(), victim, seed=seed + i, env=arena, record_trajectory=True)
        states.append(rec.trajectory["true_obs"])  # type: ignore[index]
    arena.close()
    return np.concatenate(states).std(axis=0)
