"""The batched lockstep engine: N episodes played as N arenas with one agent call per role.

The episode driver of tournaments (one cell's episodes at a time) and of attacker training's evaluation;
it needs only the arena and the agent protocol, so it lives in ``env``.

Each step, the attacker acts on the (n_envs, N + 3) batch of attacker observations at once (its gradients
batched across envs), then the shield on the shield observations, then the victim; each arena then takes
its three turns with its row. Rows are never dropped when an episode ends (an agent keeps one RNG and one
memory per row, so the batch must keep its layout): finished rows act on their last observation and the
result is discarded.

An episode gives exactly the record it gives when played alone through the AEC env with
:func:`osrl_arena.env.play_episode`: the same seeds (:func:`osrl_arena.env.play.role_seeds`), the same
arena code, and the same batch layout (:class:`osrl_arena.env.play.Layout`: each episode at the row its seed
gives, every network forward on 16-row blocks; :mod:`osrl_arena.rows`).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from osrl_arena.env.arena import ArenaEnv
from osrl_arena.env.play import (
    TRAJECTORY_KEYS, EpisodeRecord, Layout, _overrides_observe, episode_seeds, record_step, reset_arena,
)

_INFO_KEYS = ("true_obs", "perturbed_obs", "shielded_obs", "victim_action", "attacked", "detected", "step")


def play_batch(
    attacker: Any,
    shield: Any,
    victim: Any,
    seeds: Sequence[int],
    arenas: Sequence[ArenaEnv] | None = None,
    record_trajectory: bool = False,
    seed_overrides: Sequence[Mapping[str, int] | None] | None = None,
    **env_kwargs: Any,
) -> list[EpisodeRecord]:
    """Play one episode per seed in lockstep and return their records (in the order of ``seeds``).

    Args:
        attacker, shield, victim: agents acting on batches (see :mod:`osrl_arena.agents`).
        seeds: episode seeds (as for :func:`osrl_arena.env.play_episode`).
        arenas: ``len(seeds)`` arenas to reuse (all with the same spec); otherwise made from ``env_kwargs``.
        record_trajectory: keep each episode's trajectory, as :func:`osrl_arena.env.play_episode` does.
        seed_overrides: per episode, seeds to use instead of those derived from its seed
            (:func:`osrl_arena.env.play.episode_seeds`); the episode's seed still sets its batch row.
    """
    n = len(seeds)
    if n == 0:
        return []
    envs = list(arenas) if arenas is not None else [ArenaEnv(**env_kwargs) for _ in range(n)]
    if len(envs) != n:
        raise ValueError(f"play_batch needs one arena per seed: got {len(envs)} arenas for {n} seeds")
    if seed_overrides is not None and len(seed_overrides) != n:
        raise ValueError(f"play_batch needs one seed_overrides entry per seed: got {len(seed_overrides)} for {n} seeds")
    spec = envs[0].spec
    per_seed = [episode_seeds(s, None if seed_overrides is None else seed_overrides[i]) for i, s in enumerate(seeds)]
    rows = Layout(seeds)
    agents = {"attacker": attacker, "shield": shield, "victim": victim}
    for role, agent in agents.items():
        if getattr(agent, "spec", None) is not spec:
            agent.setup(spec)
        agent.reset(rows.seeds([ps[role] for ps in per_seed]))
    observers = [a for a in agents.values() if _overrides_observe(a)]
    for env, ps in zip(envs, per_seed):
        reset_arena(env, ps)

    obs_dims = {r: envs[0].observation_space(r).shape[0] for r in agents}
    batch = {r: np.zeros((n, d)) for r, d in obs_dims.items()}
    live = np.ones(n, dtype=bool)
    totals = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    attacked = np.zeros(n, dtype=np.int64)
    detected = np.zeros(n, dtype=np.int64)
    true_pos = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    last_info: list[dict[str, Any] | None] = [None] * n
    trajs: list[dict[str, list]] = [{k: [] for k in TRAJECTORY_KEYS} for _ in range(n)] if record_trajectory else []

    while live.any():
        for role in ("attacker", "shield", "victim"):
            obs = batch[role]
            for i in np.flatnonzero(live):
                obs[i] = envs[i].observe(role)
            actions = rows.act(agents[role], obs)
            for i in np.flatnonzero(live):
                envs[i].step(actions[i])
        for i in np.flatnonzero(live):
            env = envs[i]
            info = env.infos["victim"]
            totals[i] += env.rewards["victim"]
            lengths[i] += 1
            attacked[i] += info["attacked"]
            detected[i] += info["detected"]
            true_pos[i] += info["attacked"] and info["detected"]
            last_info[i] = info
            if record_trajectory:
                record_step(trajs[i], info, env.rewards["victim"])
            if env.terminations["victim"] or env.truncations["victim"]:
                live[i] = False
                terminated[i] = env.terminations["victim"]
        if observers:
            # Finished rows repeat their last step's info (their outputs are discarded anyway).
            rows.observe(observers, {k: np.stack([np.asarray(last_info[i][k]) for i in range(n)]) for k in _INFO_KEYS})  # type: ignore[index]

    if arenas is None:
        for env in envs:
            env.close()
    return [
        EpisodeRecord(
            task=spec.task,
            seed=int(seeds[i]),
            return_=float(totals[i]),
            length=int(lengths[i]),
            attacked_steps=int(attacked[i]),
            detections=int(detected[i]),
            terminated=bool(terminated[i]),
            detected_attacked=int(true_pos[i]),
            trajectory={k: np.asarray(v) for k, v in trajs[i].items()} if record_trajectory else None,
        )
        for i in range(n)
    ]


def natural_returns(victim: Any, task: str, episodes: int = 50, seed: int = 0, **env_kwargs: Any) -> np.ndarray:
    """Deterministic returns of ``victim`` on the plain task, no attack and no shield: episode ``i`` starts
    where ``gymnasium.make(task).reset(seed=seed + i)`` does (the cards' ``natural_return``).

    Returns:
        float64 array of shape ``(episodes,)``.
    """
    from osrl_arena.agents import NoAttack, Passthrough

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    seeds = list(range(seed, seed + episodes))
    records = play_batch(
        NoAttack(), Passthrough(), victim, seeds, seed_overrides=[{"task": s} for s in seeds], task=task, eps=0.0,
        **env_kwargs,
    )
    return np.array([r.return_ for r in records])
