"""The batched role view: ``rows`` episodes of one role view in lockstep, as one SB3 ``VecEnv``.

:class:`~osrl_arena.env.role.RoleEnv` plays one episode, so its fixed agents act on one real row per call:
an attack computes a whole 16-row block (:mod:`osrl_arena.rows`) for one episode, and a pool of attacks
(:class:`~osrl_arena.agents.Mixture`) computes every member's block. Here the fixed agents act once per
turn on all ``rows`` episodes at once, so the cost of a call is shared by up to 16 episodes a block::

    venv = BatchRoleEnv("Hopper-v5", "shield", {"victim": victim, "attacker": make_attacker("rs", victim)},
                        rows=16, eps=0.075, eps_unit="scale", obs_scale=scale)
    PPO("MlpPolicy", VecNormalize(VecMonitor(venv)), n_steps=128).learn(200_000)

It is a ``VecEnv`` as SB3 expects one: ``step`` takes one action per row, a row whose episode ends starts
the next at once (its ``terminal_observation`` and ``TimeLimit.truncated`` in its info), ``seed(s)`` seeds
the next ``reset``; stack observations with SB3's ``VecFrameStack`` (the same stack as
:func:`~osrl_arena.env.role.stack_history`, oldest first, zeros before the first step).

**The same episodes as the one-episode view.** Row ``i`` draws its episodes' seeds from its own stream,
each ``= i (mod 16)``, so an episode sits at the position of its block that its seed gives, as in every
other driver. An episode therefore plays exactly as the same seed played through ``RoleEnv``, the AEC env or
:func:`~osrl_arena.env.batch.play_batch` (with the same actions of the role), bit for bit: restarting a row
calls the fixed agents' ``reset_rows`` (:meth:`osrl_arena.agents.BaseAgent.reset_rows`), which leaves the
row as ``reset`` does and the other rows alone. An agent without ``reset_rows`` is refused when the view is
made; one whose ``reset`` clears state that its ``reset_rows`` does not, at its first restart.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from osrl_arena.agents import ROLES
from osrl_arena.env.arena import ArenaEnv, positive_int
from osrl_arena.env.play import Layout, _overrides_observe, role_seeds
from osrl_arena.env.role import fixed_agents, role_action, role_spaces
from osrl_arena.errors import ArenaActionError, ConfigError
from osrl_arena.rows import BLOCK

#: Most rows of one view (beyond a few blocks the fixed agents' calls no longer dominate a step).
MAX_ROWS = 256


class BatchRoleEnv(VecEnv):
    """``rows`` episodes of the ``role`` view of ``task``, in lockstep; see the module docstring.

    Args:
        task, role, others, arena_kwargs: as for :class:`~osrl_arena.env.role.RoleEnv`.
        rows: episodes played at once (SB3's ``num_envs``).
    """

    def __init__(self, task: str, role: str, others: dict[str, Any] | None = None, rows: int = BLOCK,
                 **arena_kwargs: Any) -> None:
        n = positive_int("rows", rows, BLOCK)
        if n > MAX_ROWS:
            raise ConfigError(f"rows must be at most {MAX_ROWS}, got {n}; run several processes instead")
        self.role, self.others = role, fixed_agents(role, others)
        for who, agent in self.others.items():
            if not callable(getattr(agent, "reset_rows", None)):
                raise ConfigError(
                    f"the batched {role} view restarts one row at a time, which the {who} agent "
                    f"{type(agent).__name__} cannot (it has no reset_rows(rows, seeds)); use the one-episode view "
                    "(rows=1) or give it reset_rows"
                )
        self.arenas = [ArenaEnv(task=task, **arena_kwargs) for _ in range(n)]
        self.spec_ = self.arenas[0].spec
        for agent in self.others.values():
            agent.setup(self.spec_)
        self._observers = [a for a in self.others.values() if _overrides_observe(a)]
        # Row i holds episodes whose seeds are i (mod 16): the layout of seeds 0..n-1, whatever the seeds.
        self._layout = Layout(range(n))
        self._streams: list[np.random.Generator | None] = [None] * n
        #: Each row's current episode: its seed and :func:`~osrl_arena.env.play.role_seeds`.
        self.episode_seed = np.zeros(n, dtype=np.int64)
        self.episode_seeds: list[dict[str, int]] = [{} for _ in range(n)]
        self._actions: np.ndarray | None = None
        self._turns = _turns_after(role)
        obs_space, act_space = role_spaces(self.arenas[0], role)
        super().__init__(n, obs_space, act_space)

    # ------------------------------------------------------------------------------------- episodes

    def _new_episode(self, i: int) -> dict[str, int]:
        """Draw row ``i``'s next episode (its seed ``= i (mod 16)``), reset its arena, return its seeds."""
        stream = self._streams[i]
        if stream is None:  # never seeded: fresh entropy, as an unseeded Gymnasium env
            stream = self._streams[i] = np.random.default_rng()
        seed = int(stream.integers(2**31 // BLOCK)) * BLOCK + i % BLOCK
        seeds = role_seeds(seed)
        self.episode_seed[i], self.episode_seeds[i] = seed, seeds
        self.arenas[i].reset(seed=seeds["env"])
        return seeds

    def reset(self) -> np.ndarray:
        for i, s in enumerate(self._seeds):
            if s is not None:
                self._streams[i] = np.random.default_rng(int(s))
        self._reset_seeds()
        per_row = [self._new_episode(i) for i in range(self.num_envs)]
        for who, agent in self.others.items():
            agent.reset(self._layout.seeds([s[who] for s in per_row]))
        for who in ROLES[: ROLES.index(self.role)]:  # every arena starts at the attacker's turn
            self._fixed_turn(who)
        return self._observe()

    def _restart(self, rows: np.ndarray) -> None:
        per_row = [self._new_episode(int(i)) for i in rows]
        for who, agent in self.others.items():
            agent.reset_rows([int(i) for i in rows], [s[who] for s in per_row])

    # ---------------------------------------------------------------------------------------- turns

    def _observe(self, who: str | None = None) -> np.ndarray:
        return np.stack([arena.observe(who or self.role) for arena in self.arenas])

    def _fixed_turn(self, who: str) -> None:
        if who == "shield":
            self._layout.tell_attacked(self.others[who], np.array([arena.attacked for arena in self.arenas]))
        for arena, a in zip(self.arenas, self._layout.act(self.others[who], self._observe(who))):
            arena.step(a)

    def _end_of_step(self, ended: list[int], rewards: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """After the victim's turn: rewards, the observers' info, and the rows whose episodes ended (restarted)."""
        step_infos = [arena.infos["victim"] for arena in self.arenas]
        if self._observers:
            self._layout.observe(self._observers, {k: np.stack([np.asarray(info[k]) for info in step_infos])
                                                   for k in step_infos[0]})
        done = []
        for i, arena in enumerate(self.arenas):
            rewards[i] += arena.rewards[self.role]
            infos[i] = dict(step_infos[i])
            if arena.terminations["victim"] or arena.truncations["victim"]:
                infos[i]["terminal_observation"] = arena.observe(self.role)
                infos[i]["TimeLimit.truncated"] = bool(arena.truncations["victim"] and not arena.terminations["victim"])
                done.append(i)
        if done:
            self._restart(np.asarray(done))
            ended.extend(done)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise ArenaActionError("step_wait() called without step_async(actions)")
        actions, self._actions = self._actions, None
        if actions.shape[0] != self.num_envs:
            raise ArenaActionError(
                f"the batched {self.role} view plays {self.num_envs} rows and takes one action per row, got "
                f"actions of shape {actions.shape}"
            )
        n = self.num_envs
        rewards, infos, ended = np.zeros(n), [{} for _ in range(n)], []  # type: ignore[var-annotated]
        for arena, a in zip(self.arenas, actions):
            arena.step(role_action(arena, self.role, a))
        if self.role == "victim":
            self._end_of_step(ended, rewards, infos)
        for who in self._turns:  # the fixed agents' turns up to the role's next one
            self._fixed_turn(who)
            if who == "victim":
                self._end_of_step(ended, rewards, infos)
        dones = np.zeros(n, dtype=bool)
        dones[ended] = True
        return self._observe(), rewards.astype(np.float32), dones, infos

    # --------------------------------------------------------------------------- the VecEnv protocol

    def close(self) -> None:
        for arena in self.arenas:
            arena.close()

    def _indices(self, indices: Any) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.arenas[i], attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for i in self._indices(indices):
            setattr(self.arenas[i], attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return [getattr(self.arenas[i], method_name)(*method_args, **method_kwargs) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [arena.render() for arena in self.arenas]


def _turns_after(role: str) -> tuple[str, ...]:
    """The other roles' turns, in the arena's order, from just after ``role``'s to just before its next."""
    k = ROLES.index(role)
    return tuple(ROLES[(k + j) % len(ROLES)] for j in range(1, len(ROLES)))
