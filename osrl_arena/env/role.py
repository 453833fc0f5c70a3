"""Role views: one role of the arena as a ``gymnasium.Env``, the other two roles fixed agents.

So any role trains with stable-baselines3 like any Gymnasium env (and vectorises with SB3's own vec envs)::

    venv = make_vec_env(lambda: role_env("Hopper-v5", "attacker", {"victim": victim}, eps=1.0), n_envs=2)

============  ==============================  ===================================================  ==========
role          observation                     action                                               reward
============  ==============================  ===================================================  ==========
attacker      ``[x_t, t/T, budget, allowed]``  [-1, 1]^N, scaled by eps                            -task
shield        ``[x~_t, last out, last a, 1st]`` [-1, 1]^N: a correction, output = x~ + eps * a      task
victim        the shield's output             the task's action space                              task
============  ==============================  ===================================================  ==========

The shield acts by correction because SB3 needs a bounded action space and the truth always lies within
eps of x~ (Definition 1), so nothing a useful shield could output is lost. Truncation at the task's time
limit stays truncation. ``history=k`` stacks the last k observations with supersuit's ``frame_stack_v1``
(so a learned attacker or shield can see how the state has been moving). A view plays one episode, so its
fixed agents compute a whole 16-row block per step for it; :class:`osrl_arena.env.batch_role.BatchRoleEnv`
plays many in lockstep, the same episodes bit for bit.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from osrl_arena.agents import ROLES, BaseAgent, NoAttack, Passthrough
from osrl_arena.env.arena import ArenaEnv, as_action, positive_int, shape_check
from osrl_arena.env.threat import check_finite
from osrl_arena.env.play import Layout, _overrides_observe, role_seeds
from osrl_arena.errors import ArenaError, ArtifactError


class RoleEnv(gym.Env):
    """One role of the arena as a Gymnasium env; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str, role: str, others: dict[str, Any] | None = None, **arena_kwargs: Any) -> None:
        self.role, self.others = role, fixed_agents(role, others)
        #: The episode's batch layout and seeds (:func:`osrl_arena.env.play.role_seeds`), set by reset(): a
        #: wrapper that acts for this role with an agent of its own seeds it as the batched engine would.
        self.layout = Layout([0])
        self.episode_seeds: dict[str, int] = {}
        self.arena = ArenaEnv(task=task, **arena_kwargs)
        self.render_mode = self.arena.render_mode
        self.spec_ = self.arena.spec
        for agent in self.others.values():
            agent.setup(self.arena.spec)
        self._observers = [a for a in self.others.values() if _overrides_observe(a)]
        self.observation_space, self.action_space = role_spaces(self.arena, role)

    def _advance(self) -> float:
        """Let the fixed agents act until it is this role's turn again or the episode ends."""
        arena, reward = self.arena, 0.0
        while True:
            who = arena.agent_selection
            if arena.terminations[who] or arena.truncations[who]:
                return reward
            if who == self.role:
                return reward
            if who == "shield":
                self.layout.tell_attacked(self.others[who], np.array([arena.attacked]))
            action = self.layout.act(self.others[who], arena.observe(who)[None])[0]
            arena.step(action)
            if who == "victim":
                reward += arena.rewards[self.role]
                self._notify()

    def _notify(self) -> None:
        self.layout.observe(self._observers, {k: np.asarray(v)[None] for k, v in self.arena.infos["victim"].items()})

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**31 - 1))
        seeds = self.episode_seeds = role_seeds(episode_seed)
        self.layout = Layout([episode_seed])
        for who, agent in self.others.items():
            agent.reset(self.layout.seeds([seeds[who]]))
        self.arena.reset(seed=seeds["env"])
        self._advance()
        return self.arena.observe(self.role), {}

    def step(self, action: np.ndarray):
        arena = self.arena
        arena.step(role_action(arena, self.role, action))
        reward = 0.0
        if self.role == "victim":
            reward += arena.rewards["victim"]
            self._notify()
        reward += self._advance()
        info = dict(arena.infos["victim"]) if arena.infos.get("victim") else {}
        terminated = bool(arena.terminations[self.role])
        truncated = bool(arena.truncations[self.role])
        return arena.observe(self.role), float(reward), terminated, truncated, info

    def render(self):
        return self.arena.render()

    def close(self) -> None:
        self.arena.close()


def fixed_agents(role: str, others: dict[str, Any] | None) -> dict[str, Any]:
    """The fixed agents of a ``role`` view: ``others`` checked, NoAttack and Passthrough filled in."""
    if role not in ROLES:
        raise ArenaError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    others = dict(others or {})
    unknown = set(others) - (set(ROLES) - {role})
    if unknown:
        raise ArenaError(f"others may name only the roles other than {role!r}, got {sorted(unknown)}")
    if role != "attacker":
        others.setdefault("attacker", NoAttack())
    if role != "shield":
        others.setdefault("shield", Passthrough())
    if role != "victim" and "victim" not in others:
        raise ArenaError(
            f"the {role} view needs a fixed victim: role_env(..., others={{'victim': load_victim(NAME)}})"
        )
    return others


def role_spaces(arena: ArenaEnv, role: str) -> tuple[spaces.Box, spaces.Space]:
    """The observation and action spaces of the ``role`` view (the shield's action is a correction)."""
    if role == "shield":
        return arena.observation_space(role), spaces.Box(-1.0, 1.0, (arena.spec.obs_dim,), np.float64)
    return arena.observation_space(role), arena.action_space(role)


def role_action(arena: ArenaEnv, role: str, action: Any) -> np.ndarray:
    """What the arena receives from the ``role`` view's ``action``: the action itself, or for the shield
    its output ``clip(x~ + eps * clip(correction))``."""
    act = as_action(role, action)
    if role == "shield":
        # The view's action is a correction in [-1, 1]^N (±inf is projected onto it, as the attacker's);
        # checked here, before it is mixed with x~, so a bad one is named as the shield's own.
        spec = arena.spec
        act = shape_check("shield", act, spec.obs_dim)
        check_finite("shield", act, allow_inf=True)
        act = spec.corrected_obs(arena.observe("shield"), act)
    return act


def role_env(
    task: str, role: str, others: dict[str, Any] | None = None, history: int = 1, **arena_kwargs: Any
) -> gym.Env:
    """Make the ``role`` view of the arena on ``task``; see the module docstring.

    Args:
        task: Gymnasium task id.
        role: ``attacker``, ``shield`` or ``victim``.
        others: fixed agents for the other roles (defaults: NoAttack, Passthrough; the victim is required).
        history: stack the last ``history`` observations (supersuit ``frame_stack_v1``).
        arena_kwargs: eps, attack_rate, schedule, ... as for :func:`osrl_arena.env`.
    """
    history = positive_int("history", history, 4, "or 1 for no stacking")  # before the arena is made
    return stack_history(RoleEnv(task, role, others, **arena_kwargs), history)


def stack_history(env: gym.Env, history: int) -> gym.Env:
    """``env`` with its last ``history`` observations stacked, oldest first (supersuit ``frame_stack_v1``)."""
    history = positive_int("history", history, 4, "or 1 for no stacking")
    if history > 1:
        import supersuit

        # frame_stack_v1 returns its own stack buffer on every call; users keep observations, so copy.
        env = gym.wrappers.TransformObservation(
            supersuit.frame_stack_v1(env, history), np.copy, observation_space=None
        )
    return env


class History:
    """The last ``k`` observations per row, oldest first, zeros before the first: what :func:`stack_history`
    gives a role view, kept by an agent that plays a role with a policy trained on it (learned attackers, shields)."""

    def __init__(self, k: int) -> None:
        self.k = k
        self._stack: np.ndarray | None = None

    def reset(self) -> None:
        self._stack = None  # a fresh stack of zeros at the episode's first push

    def reset_rows(self, rows: Sequence[int]) -> None:
        """Zeros in ``rows`` only: their episodes start again, the others' stacks go on."""
        if self._stack is not None:
            self._stack[np.asarray(rows, dtype=np.int64)] = 0.0

    def previous(self, n: int, d: int) -> np.ndarray:
        """The last ``k - 1`` observations (each of size ``d``) of the ``n`` rows, oldest first, zeros before the
        first: what the next :meth:`push` keeps beside its new observation."""
        if self._stack is None or self.k == 1:
            return np.zeros((n, (self.k - 1) * d))
        return self._stack[:, d:].copy()

    def push(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if self.k == 1:
            return obs
        n, d = obs.shape
        if self._stack is None:
            self._stack = np.zeros((n, self.k * d))
        elif self._stack.shape[0] != n:
            raise RuntimeError(
                f"a learned agent stacks {self.k} steps per row: it was reset for {self._stack.shape[0]} rows "
                f"but got {n}; call reset(seeds) with one seed per row"
            )
        self._stack[:, :-d] = self._stack[:, d:]
        self._stack[:, -d:] = obs
        return self._stack


def card_history(policy: Any) -> int:
    """The ``history: k`` of a learned policy's card (default 1): how many role observations it stacks."""
    history = policy.card.get("history", 1)
    if not isinstance(history, int) or isinstance(history, bool) or history < 1:
        raise ArtifactError(f"{policy.path}: the card's history must be an integer >= 1, got {history!r}")
    return history


def check_role_policy(policy: Any, label: str, role: str, history: int, task: str, obs: tuple[int, str],
                      out: tuple[int, str]) -> None:
    """Raise :class:`ArtifactError` unless ``policy`` (a loaded SB3 policy with ``obs_dim``, ``act_dim`` and
    action bounds) maps ``history`` stacked observations of the ``role`` view to actions in ``[-1, 1]``.

    ``obs`` and ``out`` are ``(size, what)`` of one observation and of an action, ``label`` names the agent
    in the message (``"a learned shield"``)."""
    k, (n_in, inputs), (n_out, outputs) = history, obs, out
    if (policy.obs_dim, policy.act_dim) != (k * n_in, n_out):
        stacked = f" x {k} stacked steps" if k > 1 else ""
        raise ArtifactError(
            f"{policy.path}: {label} for {task} maps observations ({k * n_in},) = [{inputs}]{stacked} to {outputs} "
            f"({n_out},), but this policy maps ({policy.obs_dim},) to ({policy.act_dim},); train it on the arena's "
            f"{role} role view of {task}"
        )
    if not (np.allclose(policy.act_low, -1.0) and np.allclose(policy.act_high, 1.0)):
        raise ArtifactError(
            f"{policy.path}: {label}'s actions live in [-1, 1], but this policy's action bounds are "
            f"[{policy.act_low}, {policy.act_high}]; train it on the arena's {role} role view"
        )


class PolicyAgent(BaseAgent):
    """Base of an agent that plays a role with a policy trained in that role's view (a learned attacker or
    shield): the policy (a safely loaded SB3 policy), and the stack of its last ``history`` inputs per row."""

    def __init__(self, policy: Any, history: int = 1) -> None:
        super().__init__()
        self.policy = policy
        self.path = policy.path
        self.sha256 = policy.sha256
        self.name = f"learned:{policy.name}"
        self.history = history
        self._frames = History(history)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        self._frames.reset()

    def reset_rows(self, rows: Sequence[int], seeds: Sequence[int]) -> None:
        super().reset_rows(rows, seeds)
        self._frames.reset_rows(rows)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, sha256={self.sha256[:12]}...)"
