"""The arena: a PettingZoo AEC environment where attacker, shield and victim act in turn on a MuJoCo task.

Every step of the underlying Gymnasium task is three turns (OSRL paper, Algorithm 2):

1. ``attacker`` observes the true observation x_t, the step index t/T, its remaining attack budget and
   whether this step may be attacked; it outputs a in [-1, 1]^N, and x~_t = clip(x_t + eps * a, L, U).
2. ``shield`` observes x~_t, its own last output and the victim's last action (so that a memoryless learned
   shield can exist), and outputs the observation the victim will act on.
3. ``victim`` observes the shield's output and outputs the task action; the task then steps from the TRUE
   state: the adversary changes observations, never the dynamics.

A Parallel env cannot express this (the shield needs this step's perturbation, the victim this step's
shield output), so the env is AEC only and not parallelizable.

==================  =====================================================================================
Agents              ``attacker``, ``shield``, ``victim`` (in that order, every task step)
Attacker obs        ``[x_t (N), t/T, budget left, allowed]``, Box(-inf, inf, (N+3,))
Attacker action     Box(-1, 1, (N,)); anything outside is projected (±inf allowed, NaN raises)
Shield obs          ``[x~_t (N), last output (N), victim's last action (M), first step]``
Shield action       the observation the victim acts on: Box(L, U, (N,)); must be finite
Victim obs          Box(L, U, (N,))
Victim action       the task's action space; must be finite
Rewards             victim and shield: the task reward; attacker: its negative (zero-sum)
Infos               after the victim's turn, every agent: ``true_obs``, ``perturbed_obs``,
                    ``shielded_obs``, ``victim_action``, ``attacked``, ``detected``, ``step``,
                    ``next_obs`` (the task's next true observation), and the task's named reward terms
                    (e.g. ``reward_forward``)
Termination         all agents together, when the task terminates; truncation at the task's time limit
==================  =====================================================================================

Arguments of :func:`env`: ``task`` (Gymnasium id), ``eps`` (scalar or per feature), ``eps_unit``
(``raw``, ``std`` with ``obs_std``, or ``scale`` with ``obs_scale``: the victim card's fixed per-feature scale,
SA_DDPG's ``state_std`` for its agents), ``attack_rate`` (rho), ``schedule`` (``bernoulli``, ``burst``,
``budget``), ``burst_length``, ``low``/``high`` (bounds of perceived observations; default the task's
observation space), ``max_episode_steps`` (default the task's), ``render_mode`` (``rgb_array``),
``task_kwargs`` (passed to ``gymnasium.make``, e.g. ``{"terminate_when_unhealthy": False}``), ``task_env`` (a
Gymnasium env already made as ``gymnasium.make(task, **task_kwargs)``, to play in instead of making one: building
a MuJoCo model costs about 20 ms, so a runner playing many cells keeps its task envs; every episode resets it).

``reset(seed, options={"task_seed": s})`` resets the Gymnasium task itself with ``s`` (the schedule still
follows ``seed``), so the episode starts where ``gymnasium.make(task).reset(seed=s)`` does: to replay an
episode of the plain task in the arena.

Version History:
    * v0: initial release.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv

from osrl_arena.agents import ROLES, ArenaSpec
from osrl_arena.env.tasks import get_task
from osrl_arena.env.threat import Schedule, check_finite, perturb, resolve_eps, unit_scale
from osrl_arena.errors import ArenaActionError, ArenaError


def positive_int(name: str, value: Any, example: int, alternative: str = "") -> int:
    """``value`` if it is a whole number >= 1 (an int, not a bool), else :class:`ArenaError` naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        kind = type(value).__name__
        raise ArenaError(
            f"{name} must be a whole number >= 1 (an int), got {value!r} ({kind}); pass e.g. {name}={example}"
            + (f", {alternative}" if alternative else "")
        )
    return int(value)


def as_action(agent: str, action: Any, copy: bool = False) -> np.ndarray:
    """``action`` as a float64 array, or :class:`ArenaActionError` naming ``agent`` if it is not numbers."""
    try:
        return np.array(action, dtype=np.float64) if copy else np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ArenaActionError(
            f"agent {agent!r} returned an action that is not an array of numbers ({type(action).__name__}: "
            f"{' '.join(str(err).split())}); return a float array"
        ) from err


def shape_check(agent: str, act: np.ndarray, size: int) -> np.ndarray:
    """``act`` as shape ``(size,)`` (any shape of ``size`` numbers is flattened), or :class:`ArenaActionError`
    naming ``agent``, the expected and the received shape."""
    if act.shape != (size,):
        if act.size == size:
            return act.reshape(size)
        raise ArenaActionError(
            f"agent {agent!r} returned an action of shape {act.shape}; expected ({size},): return one action "
            f"of {size} numbers per step"
        )
    return act


class ArenaEnv(AECEnv):
    """The attacker / shield / victim arena on one Gymnasium task. See the module docstring."""

    metadata = {"name": "osrl_arena_v0", "render_modes": ["rgb_array"], "is_parallelizable": False}

    def __init__(
        self,
        task: str = "Hopper-v5",
        eps: float | np.ndarray | None = None,
        attack_rate: float = 1.0,
        schedule: str = "bernoulli",
        eps_unit: str = "raw",
        obs_std: np.ndarray | None = None,
        obs_scale: np.ndarray | None = None,
        burst_length: float = 10.0,
        low: float | np.ndarray | None = None,
        high: float | np.ndarray | None = None,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        task_kwargs: dict[str, Any] | None = None,
        task_env: gym.Env | None = None,
    ) -> None:
        super().__init__()
        spec = get_task(task)
        T = None
        if max_episode_steps is not None:
            T = positive_int("max_episode_steps", max_episode_steps, 1000, "or None for the task's own limit")
        if render_mode not in (None, "rgb_array"):
            raise ArenaError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        # Stepped unwrapped, with the time limit applied here: Gymnasium's wrapper chain costs 10-20 us a
        # step, a noticeable share of a MuJoCo step. The wrapped env is kept for closing and rendering.
        if task_env is None:
            task_env = gym.make(task, render_mode=render_mode, **(task_kwargs or {}))
        elif task_env.spec is None or task_env.spec.id != task or getattr(task_env, "render_mode", None) != render_mode:
            made = getattr(task_env.spec, "id", None)
            raise ArenaError(
                f"task_env must be an env of {task!r} made by gymnasium.make with render_mode={render_mode!r}, got one "
                f"of {made!r} with render_mode={getattr(task_env, 'render_mode', None)!r}; pass task_env=None to make one"
            )
        self._wrapped = task_env
        self.task_env = self._wrapped.unwrapped
        obs_space = self._wrapped.observation_space
        act_space = self._wrapped.action_space
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise ArenaError(f"{task}: the arena needs a flat Box observation space, got {obs_space}")
        n, m = obs_space.shape[0], act_space.shape[0]
        self.T = int(T or self._wrapped.spec.max_episode_steps or spec.max_episode_steps)
        lo = np.broadcast_to(np.asarray(obs_space.low if low is None else low, np.float64), (n,)).copy()
        hi = np.broadcast_to(np.asarray(obs_space.high if high is None else high, np.float64), (n,)).copy()
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise ArenaError(f"bounds must satisfy low <= high in every feature, got low={lo}, high={hi}")
        eps_arr = resolve_eps(spec.middle_eps if eps is None else eps, n, eps_unit, obs_std, obs_scale)
        unit = unit_scale(n, eps_unit, obs_std, obs_scale)
        self.spec = ArenaSpec(
            task=task,
            obs_dim=n,
            act_dim=m,
            eps=eps_arr,
            low=lo,
            high=hi,
            act_low=act_space.low.astype(np.float64),
            act_high=act_space.high.astype(np.float64),
            max_episode_steps=self.T,
            attack_rate=float(attack_rate),
            schedule=schedule,
            eps_unit=eps_unit,
            unit=unit,
        )
        self.schedule = Schedule(schedule, attack_rate, self.T, burst_length)
        # With no finite bound (the MuJoCo tasks' default), clipping to the bounds is the identity: skip it.
        self._bounded = bool(np.isfinite(lo).any() or np.isfinite(hi).any())

        self.possible_agents = list(ROLES)
        self.agents = list(ROLES)
        inf = np.inf
        self.observation_spaces = {
            "attacker": spaces.Box(-inf, inf, (n + 3,), np.float64),
            "shield": spaces.Box(-inf, inf, (2 * n + m + 1,), np.float64),
            "victim": spaces.Box(lo, hi, (n,), np.float64),
        }
        self.action_spaces = {
            "attacker": spaces.Box(-1.0, 1.0, (n,), np.float64),
            "shield": spaces.Box(lo, hi, (n,), np.float64),
            "victim": act_space,
        }
        # Observation buffers, filled in place each turn.
        self._att_obs = np.zeros(n + 3)
        self._shield_obs = np.zeros(2 * n + m + 1)
        self._victim_obs = np.zeros(n)
        self._x = np.zeros(n)
        self._xt = np.zeros(n)
        self._xc = np.zeros(n)  # the true observation clipped into the bounds
        self._work = (np.zeros(n), np.zeros(n, dtype=bool))  # scratch of the threat model
        self._zero_bytes = np.zeros(n).tobytes()  # an all-zero perturbation, compared bytewise
        self._rng = np.random.default_rng()
        self._t = 0
        self._allowed = False
        self._attacked = False
        self._needs_reset = True
        self._seeded = False

    # -- PettingZoo API -------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def observe(self, agent: str) -> np.ndarray:
        if agent == "attacker":
            return self._att_obs.copy()
        if agent == "shield":
            return self._shield_obs.copy()
        return self._victim_obs.copy()

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        # One seed drives everything random in the env: the task's initial state and the schedule. Without
        # a seed, both continue their random streams (Gymnasium's convention), once seeded.
        # Other options are ignored, as PettingZoo's api_test expects.
        task_seed = (options or {}).get("task_seed")
        if task_seed is not None and (isinstance(task_seed, bool) or not isinstance(task_seed, (int, np.integer))):
            raise ArenaError(f"reset option task_seed must be an int or None, got {task_seed!r}")
        if seed is not None or not self._seeded:
            seq = np.random.SeedSequence(seed)
            derived, sched_seed = (int(s.generate_state(1)[0]) for s in seq.spawn(2))
            self._rng = np.random.default_rng(sched_seed)
            x, _ = self.task_env.reset(seed=derived if task_seed is None else int(task_seed))
            self._seeded = True
        else:
            x, _ = self.task_env.reset(seed=None if task_seed is None else int(task_seed))
        self.schedule.reset(self._rng)
        self.agents = list(ROLES)
        self.rewards = {a: 0.0 for a in ROLES}
        self._cumulative_rewards = {a: 0.0 for a in ROLES}
        self.terminations = {a: False for a in ROLES}
        self.truncations = {a: False for a in ROLES}
        self.infos = {a: {} for a in ROLES}
        self._t = 0
        self._x = np.array(x, dtype=np.float64)  # fresh: the last episode's infos keep the old buffer
        # First step: no last output, no last action (zeros; the flag says so). The true x_0 must not
        # leak into the shield's observation.
        self._shield_obs[:] = 0.0
        self._shield_obs[-1] = 1.0
        self._victim_obs[:] = 0.0
        self._begin_step()
        self.agent_selection = "attacker"
        self._needs_reset = False

    def _begin_step(self) -> None:
        n = self.spec.obs_dim
        self._allowed = self.schedule.allowed()
        a = self._att_obs
        a[:n] = self._x
        a[n] = self._t / self.T
        a[n + 1] = self.schedule.budget_left()
        a[n + 2] = 1.0 if self._allowed else 0.0
        if self._bounded:
            np.minimum(self._x, self.spec.high, out=self._xc)
            np.maximum(self._xc, self.spec.low, out=self._xc)
        else:
            self._xc[:] = self._x

    def step(self, action: np.ndarray | None) -> None:
        if self._needs_reset:
            raise ArenaError("step() called before reset(); call env.reset(seed=...) first")
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        if action is None:
            raise ArenaActionError(f"agent {agent!r} passed action None on a live step; pass an array")
        # The victim's action is clipped in place and kept in the infos: copy it; the others are only read.
        act = as_action(agent, action, copy=agent == "victim")
        self._cumulative_rewards[agent] = 0.0
        if agent == "attacker":
            self._attacker_turn(act)
        elif agent == "shield":
            self._shield_turn(act)
        else:
            self._victim_turn(act)

    # -- the three turns ------------------------------------------------------------------------------
    _shape_check = staticmethod(shape_check)

    def _attacker_turn(self, act: np.ndarray) -> None:
        n = self.spec.obs_dim
        act = self._shape_check("attacker", act, n)
        # A zero perturbation (NoAttack, an attacker resting) changes nothing: x~ is the clipped truth. The
        # bytewise compare costs a fraction of a microsecond against several for the threat model.
        zero = act.tobytes() == self._zero_bytes
        if not zero:
            check_finite("attacker", act, allow_inf=True)
        if self._allowed and not zero:
            perturb(
                self._x, act, self.spec.eps, self.spec.low, self.spec.high, out=self._xt, bounded=self._bounded,
                work=self._work,
            )
            # Attacked only if the observation changed (zeros spend no budget). Compared bytewise: a
            # fraction of a microsecond against several for array_equal (here -0.0 differs from 0.0).
            self._attacked = self._xt.tobytes() != self._xc.tobytes()
        else:
            self._xt[:] = self._xc  # dropped: the observation is the (clipped) truth
            self._attacked = False
        self._shield_obs[:n] = self._xt
        self._zero_step_rewards()
        self.agent_selection = "shield"

    def _shield_turn(self, act: np.ndarray) -> None:
        act = self._shape_check("shield", act, self.spec.obs_dim)
        check_finite("shield", act)
        if self._bounded:
            np.minimum(act, self.spec.high, out=self._victim_obs)
            np.maximum(self._victim_obs, self.spec.low, out=self._victim_obs)
        else:
            self._victim_obs[:] = act
        self._zero_step_rewards()
        self.agent_selection = "victim"

    def _victim_turn(self, act: np.ndarray) -> None:
        spec = self.spec
        n, m = spec.obs_dim, spec.act_dim
        act = self._shape_check("victim", act, m)
        check_finite("victim", act)
        np.minimum(np.maximum(act, spec.act_low, out=act), spec.act_high, out=act)
        x_next, reward, terminated, _, task_info = self.task_env.step(act)
        self._t += 1
        truncated = (not terminated) and self._t >= self.T
        self.schedule.record(self._attacked)
        x_new = np.array(x_next, dtype=np.float64)
        # The infos keep this step's buffers themselves; the next step writes into fresh ones (cheaper than
        # copying them here).
        info = {
            **task_info,
            "true_obs": self._x,
            "perturbed_obs": self._xt,
            "shielded_obs": self._victim_obs.copy(),
            "victim_action": act,
            "attacked": self._attacked,
            "detected": self._victim_obs.tobytes() != self._xt.tobytes(),
            "step": self._t - 1,
            "next_obs": x_new,
        }
        r = float(reward)
        rewards, cumulative, infos = self.rewards, self._cumulative_rewards, self.infos
        rewards["attacker"], rewards["shield"], rewards["victim"] = -r, r, r
        cumulative["attacker"] -= r
        cumulative["shield"] += r
        cumulative["victim"] += r
        infos["attacker"] = infos["shield"] = infos["victim"] = info
        # The shield's memory for the next step: its last output and the victim's last action.
        self._shield_obs[n : 2 * n] = self._victim_obs
        self._shield_obs[2 * n : 2 * n + m] = act
        self._shield_obs[-1] = 0.0
        self._x = x_new
        self._xt = np.empty_like(self._x)
        if terminated or truncated:
            for a in ROLES:
                self.terminations[a] = bool(terminated)
                self.truncations[a] = bool(truncated)
        self._begin_step()
        self.agent_selection = "attacker"

    def _zero_step_rewards(self) -> None:
        # Rewards come from task steps; the attacker's and shield's turns earn nothing themselves.
        r = self.rewards
        if r["victim"] or r["attacker"] or r["shield"]:
            r["attacker"] = r["shield"] = r["victim"] = 0.0

    # -- the rest ------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; make the env with render_mode='rgb_array'")
            return None
        return self.task_env.render()

    def close(self) -> None:
        self._wrapped.close()

    @property
    def true_state_obs(self) -> np.ndarray:
        """The task's current true observation x_t."""
        return self._x.copy()

    @property
    def attacked(self) -> bool:
        """Whether the attacker changed this step's observation (after its turn; the victim's info repeats it).
        An oracle shield (a diagnostic) is told this before it acts: :meth:`osrl_arena.env.play.Layout.tell_attacked`."""
        return bool(self._attacked)


def env(**kwargs: Any) -> ArenaEnv:
    """Make the arena; see :class:`ArenaEnv` for the arguments."""
    return ArenaEnv(**kwargs)
