"""The batched lockstep engine: N episodes of one arena played at once, one agent call per role and step.

The episode driver of tournaments (one cell's episodes at a time) and of attacker training's evaluation;
it needs only the arena and the agent protocol, so it lives in ``env``.

Each step, the attacker acts on the (n_envs, N + 3) batch of attacker observations at once (its gradients
batched across envs), then the shield on the shield observations, then the victim. The arena's three turns
(:class:`osrl_arena.env.arena.ArenaEnv`: the threat model, the checks, the shield's memory, the schedule) run
on all live rows at once in numpy (:class:`Lockstep`), and the task steps through
:class:`osrl_arena.env.physics.BatchPhysics`: one ``mj_step`` call per row, observation, reward and
termination vectorised. Rows are never dropped when an episode ends (an agent keeps one RNG and one memory per
row, so the batch must keep its layout): finished rows show the agents their last observation, their actions
are ignored, and neither the arena nor the physics spends anything on them.

An episode gives exactly the record it gives when played alone through the AEC env with
:func:`osrl_arena.env.play_episode`: the same seeds (:func:`osrl_arena.env.play.role_seeds`), the same
floating-point operations on each row as the AEC env's turns and Gymnasium's ``step``, and the same batch
layout (:class:`osrl_arena.env.play.Layout`: each episode at the row its seed gives, every network forward
on 16-row blocks; :mod:`osrl_arena.rows`). ``tests/test_engine.py`` and ``tests/test_physics.py`` hold it.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from osrl_arena.env.arena import ArenaEnv, as_action
from osrl_arena.env.physics import BatchPhysics
from osrl_arena.env.play import (
    TRAJECTORY_KEYS, EpisodeRecord, Layout, _overrides_observe, episode_seeds, reset_arena,
)
from osrl_arena.env.threat import check_finite, perturb
from osrl_arena.errors import ArenaActionError

_INFO_KEYS = ("true_obs", "perturbed_obs", "shielded_obs", "victim_action", "attacked", "detected", "step")


def _rows_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row, whether two float64 arrays (k, d) differ in any bit (the AEC env compares ``tobytes()``)."""
    return (a.view(np.uint64) != b.view(np.uint64)).any(axis=1)


class Lockstep:
    """The arena's turns on the live rows of a batch of arenas of one spec (see the module docstring).

    Made after each arena was reset for its episode: it takes over each row's true observation, schedule and
    RNG from its arena, and steps the rows' tasks itself (the arenas are not stepped, and are left reset).
    """

    def __init__(self, envs: Sequence[ArenaEnv]) -> None:
        self.envs = list(envs)
        first = self.envs[0]
        self.spec = spec = first.spec
        n, N, M = len(self.envs), spec.obs_dim, spec.act_dim
        self.n, self.N, self.M, self.T = n, N, M, first.T
        self.bounded = first._bounded
        self.physics = BatchPhysics([e.task_env for e in self.envs])
        self.x = np.array([e._x for e in self.envs], dtype=np.float64).reshape(n, N)
        self.xc = np.array([e._xc for e in self.envs], dtype=np.float64).reshape(n, N)
        self.xt = np.zeros((n, N))
        self.victim_obs = np.zeros((n, N))
        self.shield_obs = np.zeros((n, 2 * N + M + 1))
        self.shield_obs[:, -1] = 1.0
        self.att_obs = np.zeros((n, N + 3))
        self.t = np.zeros(n, dtype=np.int64)
        self.attacked = np.zeros(n, dtype=bool)
        # The schedules: each row's step-0 decision was drawn at reset; the rest of its uniforms are drawn
        # now, in the order the AEC env draws them (one per step), from the row's own generator. Rows may
        # differ in their attack rate (a tournament plays the cells of several rates as one batch), not in
        # the schedule's kind.
        scheds = [e.schedule for e in self.envs]
        modes = sorted({s.mode for s in scheds})
        if len(modes) != 1:
            raise ValueError(f"Lockstep plays arenas of one schedule kind, got {', '.join(modes)}")
        self.mode = modes[0]
        self.rate = np.array([s.rate for s in scheds], dtype=np.float64)
        self.p_on = np.array([s.p_on for s in scheds], dtype=np.float64)
        self.p_off = np.array([s.p_off for s in scheds], dtype=np.float64)
        self.budget_total = np.array([s.budget_total for s in scheds], dtype=np.int64)
        self.allowed = np.array([e._allowed for e in self.envs], dtype=bool)
        self.on = np.array([e.schedule.on for e in self.envs], dtype=bool)
        self.used = np.zeros(n, dtype=np.int64)
        draws = (self.mode == "burst") | ((self.mode == "bernoulli") & (0.0 < self.rate) & (self.rate < 1.0))
        self.u = np.zeros((n, self.T))
        for i in np.flatnonzero(draws):
            self.u[i] = scheds[i].rng.random(self.T)
        self._fill_attacker_obs(np.arange(n))

    # -- what the agents see ------------------------------------------------------------------------------
    def _fill_attacker_obs(self, rows: np.ndarray) -> None:
        N = self.N
        a = self.att_obs
        a[rows, :N] = self.x[rows]
        a[rows, N] = self.t[rows] / self.T
        if self.mode == "budget":
            a[rows, N + 1] = (self.budget_total[rows] - self.used[rows]) / max(1, self.T)
        else:
            a[rows, N + 1] = self.rate[rows]
        a[rows, N + 2] = np.where(self.allowed[rows], 1.0, 0.0)

    def _next_allowed(self, rows: np.ndarray) -> None:
        """The schedule's decision for the step each of ``rows`` is now at (``Schedule.allowed``)."""
        if self.mode == "bernoulli":
            rate = self.rate[rows]
            self.allowed[rows] = (rate >= 1.0) | ((rate > 0.0) & (self.u[rows, self.t[rows] - 1] < rate))
        elif self.mode == "burst":
            on = self.on[rows]
            u = self.u[rows, self.t[rows] - 1]
            self.allowed[rows] = on & (self.rate[rows] > 0.0)
            self.on[rows] = np.where(on, u >= self.p_off[rows], u < self.p_on[rows])
        else:
            self.allowed[rows] = self.used[rows] < self.budget_total[rows]

    # -- the three turns ----------------------------------------------------------------------------------
    @staticmethod
    def _shape(agent: str, act: np.ndarray, k: int, size: int) -> np.ndarray:
        if act.shape != (k, size):
            if act.ndim >= 1 and act.shape[0] == k and act[0].size == size:
                return act.reshape(k, size)
            got = act.shape[1:] if act.ndim >= 1 else act.shape
            raise ArenaActionError(
                f"agent {agent!r} returned an action of shape {got}; expected ({size},): return one action "
                f"of {size} numbers per step"
            )
        return act

    @staticmethod
    def _finite(agent: str, act: np.ndarray, allow_inf: bool = False) -> None:
        bad = np.isnan(act) if allow_inf else ~np.isfinite(act)
        if bad.any():
            check_finite(agent, act[np.flatnonzero(bad.any(axis=1))[0]], allow_inf=allow_inf)

    def attacker_turn(self, rows: np.ndarray, act: np.ndarray) -> None:
        act = self._shape("attacker", as_action("attacker", act), len(rows), self.N)
        zero = ~(act.view(np.uint64) != 0).any(axis=1)  # all +0.0: changes nothing (the AEC env's bytewise test)
        self._finite("attacker", act[~zero], allow_inf=True)
        xc = self.xc[rows]
        xt = xc.copy()
        attacked = np.zeros(len(rows), dtype=bool)
        hit = self.allowed[rows] & ~zero
        if hit.any():
            spec = self.spec
            pert = perturb(self.x[rows[hit]], act[hit], spec.eps, spec.low, spec.high, bounded=self.bounded,
                           work=(np.zeros((int(hit.sum()), self.N)), np.zeros((int(hit.sum()), self.N), dtype=bool)))
            xt[hit] = pert
            attacked[hit] = _rows_differ(pert, xc[hit])
        self.xt[rows] = xt
        self.attacked[rows] = attacked
        self.shield_obs[rows, : self.N] = xt

    def shield_turn(self, rows: np.ndarray, act: np.ndarray) -> None:
        act = self._shape("shield", as_action("shield", act), len(rows), self.N)
        self._finite("shield", act)
        if self.bounded:
            act = np.maximum(np.minimum(act, self.spec.high), self.spec.low)
        self.victim_obs[rows] = act

    def victim_turn(self, rows: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """The victim's turn and the task step on ``rows``: ``(reward, terminated, truncated, info)`` of each."""
        spec = self.spec
        N, M = self.N, self.M
        act = self._shape("victim", as_action("victim", act, copy=True), len(rows), M)
        self._finite("victim", act)
        np.minimum(np.maximum(act, spec.act_low, out=act), spec.act_high, out=act)
        x_next, reward, terminated = self.physics.step(rows, act)
        t = self.t[rows] + 1
        self.t[rows] = t
        truncated = ~terminated & (t >= self.T)
        self.used[rows] += self.attacked[rows]
        victim_obs = self.victim_obs[rows]
        info = {
            "true_obs": self.x[rows],
            "perturbed_obs": self.xt[rows],
            "shielded_obs": victim_obs,
            "victim_action": act,
            "attacked": self.attacked[rows].copy(),
            "detected": _rows_differ(victim_obs, self.xt[rows]),
            "step": t - 1,
            "next_obs": x_next,
        }
        s = self.shield_obs
        s[rows, N : 2 * N] = victim_obs
        s[rows, 2 * N : 2 * N + M] = act
        s[rows, -1] = 0.0
        self.x[rows] = x_next
        if self.bounded:
            self.xc[rows] = np.maximum(np.minimum(x_next, spec.high), spec.low)
        else:
            self.xc[rows] = x_next
        self._next_allowed(rows)
        self._fill_attacker_obs(rows)
        return reward, terminated, truncated, info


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
        arenas: ``len(seeds)`` arenas to reuse; otherwise made from ``env_kwargs``. They are reset for their
            episodes, and their tasks stepped; the arenas themselves are not stepped. They share one spec, except
            that their schedules may differ in attack rate (:func:`same_game`); the agents are set up with the
            first arena's spec, so an agent that reads ``spec.attack_rate`` (a timed attack,
            ``reads_attack_rate``) must not play arenas of several rates at once (ValueError).
            A seed may repeat (the same episode in arenas of several rates): the k-th arena of a seed's residue
            plays in batch block k (:func:`osrl_arena.rows.layout`), so each plays as it would alone.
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
    rates = {float(e.schedule.rate) for e in envs}
    for env in envs[1:]:
        if env.spec is not spec and not same_game(env.spec, spec):
            raise ValueError(f"play_batch's arenas must share one spec up to the attack rate: {env.spec.task} eps "
                             f"{env.spec.eps} vs {spec.task} eps {spec.eps}")
    if len(rates) > 1 and getattr(attacker, "reads_attack_rate", False):
        raise ValueError(f"attacker {getattr(attacker, 'name', '')!r} reads spec.attack_rate: play arenas of one rate "
                         f"at a time, got rates {sorted(rates)}")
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
    game = Lockstep(envs)

    live = np.ones(n, dtype=bool)
    totals = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    attacked = np.zeros(n, dtype=np.int64)
    detected = np.zeros(n, dtype=np.int64)
    true_pos = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    # Each episode's last step info (finished rows repeat theirs to the observers; their outputs are discarded).
    last = {k: np.zeros((n, spec.obs_dim)) for k in ("true_obs", "perturbed_obs", "shielded_obs")}
    last.update(victim_action=np.zeros((n, spec.act_dim)), attacked=np.zeros(n, bool), detected=np.zeros(n, bool),
                step=np.zeros(n, np.int64))
    trajs: list[dict[str, list]] = [{k: [] for k in TRAJECTORY_KEYS} for _ in range(n)] if record_trajectory else []

    live_rows = np.arange(n)
    while len(live_rows):
        game.attacker_turn(live_rows, rows.act(attacker, game.att_obs)[live_rows])
        rows.tell_attacked(shield, game.attacked)
        game.shield_turn(live_rows, rows.act(shield, game.shield_obs)[live_rows])
        reward, term, trunc, info = game.victim_turn(live_rows, rows.act(victim, game.victim_obs)[live_rows])
        totals[live_rows] += reward
        lengths[live_rows] += 1
        attacked[live_rows] += info["attacked"]
        detected[live_rows] += info["detected"]
        true_pos[live_rows] += info["attacked"] & info["detected"]
        for k in _INFO_KEYS:
            last[k][live_rows] = info[k]
        if record_trajectory:
            for j, i in enumerate(live_rows):
                traj = trajs[i]
                for k in TRAJECTORY_KEYS:
                    traj[k].append(float(reward[j]) if k == "reward" else _item(info[k][j]))
        done = term | trunc
        if done.any():
            terminated[live_rows[done]] = term[done]
            live[live_rows[done]] = False
            live_rows = live_rows[~done]
            rows.finished(~live)
        if observers:
            rows.observe(observers, last)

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


def same_game(a: Any, b: Any) -> bool:
    """Whether two arena specs differ at most in ``attack_rate`` (the one field no agent but a timed attack
    reads), so their arenas can share agents in one batch."""
    import dataclasses

    for f in dataclasses.fields(a):
        if f.name == "attack_rate":
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _item(v: Any) -> Any:
    """A trajectory entry as the AEC env's info holds it: a copy of an array row, a Python bool or int."""
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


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
