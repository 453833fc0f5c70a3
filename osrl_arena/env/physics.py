"""Batched task physics: many episodes of one MuJoCo v5 task stepped without Gymnasium's per-env Python.

Gymnasium's ``step`` is C (``mj_step``) wrapped in about as much Python again: the action check, the
``is_healthy`` property (twice a step on Hopper), ``state_vector``, ``_get_obs``, the reward terms and their
info dict. :class:`BatchPhysics` keeps each episode's own Gymnasium env, ``MjModel`` and ``MjData`` (so
resets, seeding and rendering stay Gymnasium's), but a step is one ``mj_step`` call per row followed by the
observation, reward and termination of every row at once, in numpy, with the same floating-point
operations in the same order as the v5 env's ``step``: every value equals Gymnasium's bit for bit
(``tests/test_physics.py`` steps each task beside ``gymnasium.make(task)``).

Each kernel reads the env's own parameters (``_ctrl_cost_weight``, ``_healthy_z_range``, ...), so a task
made with other ``task_kwargs`` is stepped with those. A task without a kernel (``Pendulum-v1``, a
Gymnasium task the arena does not know, an env made to render) is stepped through its own ``step``, row by
row: slower, and the same numbers.

==========================  ==========================================================================
kernel                      tasks (unwrapped env classes)
==========================  ==========================================================================
``_Hopper``, ``_Walker2d``  ``Hopper-v5``, ``Walker2d-v5``: velocities clipped at +-10 in the observation
``_Ant``                    ``Ant-v5`` and ``sa_ddpg/Ant-v5`` (contact forces in the cost either way)
``_HalfCheetah``            ``HalfCheetah-v5``
``_InvertedPendulum``       ``InvertedPendulum-v5``
``_Reacher``                ``Reacher-v5`` and ``sa_ddpg/Reacher-v5`` (its distance per row:
                            ``np.linalg.norm`` is a BLAS dot, kept as Gymnasium calls it)
==========================  ==========================================================================
"""

from __future__ import annotations

from typing import Any, Sequence

import mujoco
import numpy as np

#: Velocity bound of Hopper's and Walker2d's observations (v5 ``_get_obs``).
VELOCITY_CLIP = 10.0


class _Kernel:
    """The v5 ``step`` of one task family, vectorised over rows; subclasses say what the reward needs."""

    #: Classes (by ``__name__`` of the unwrapped env's class and its bases' chain) this kernel steps.
    classes: tuple[str, ...] = ()
    #: Number of zero features a layout variant appends to the observation (osrl_arena.env.layouts).
    pad = 0

    def __init__(self, env: Any) -> None:
        self.env = env
        self.dt = env.dt

    def before(self, datas: Sequence[Any]) -> np.ndarray | None:
        """What the reward needs from the state before the step (e.g. the x position), or None."""
        return None

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError  # pragma: no cover - abstract

    def padded(self, obs: np.ndarray) -> np.ndarray:
        if not self.pad:
            return obs
        return np.concatenate([obs, np.zeros((obs.shape[0], self.pad))], axis=1)


def _qpos(datas: Sequence[Any]) -> np.ndarray:
    return np.array([d.qpos for d in datas])


def _qvel(datas: Sequence[Any]) -> np.ndarray:
    return np.array([d.qvel for d in datas])


def _control_cost(weight: float, act: np.ndarray) -> np.ndarray:
    # v5: weight * np.sum(np.square(action)); a row-wise sum over the contiguous last axis runs numpy's
    # pairwise summation on each row exactly as the 1-D sum does.
    return weight * np.sum(np.square(act), axis=1)


class _Planar(_Kernel):
    """Hopper and Walker2d: x velocity forward reward, healthy reward, control cost, clipped velocities."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        if not env._exclude_current_positions_from_observation:
            raise NotImplementedError("observations with the x position")

    def before(self, datas: Sequence[Any]) -> np.ndarray:
        return np.array([d.qpos[0] for d in datas])

    def healthy(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        raise NotImplementedError  # pragma: no cover - abstract

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.env
        qpos, qvel = _qpos(datas), _qvel(datas)
        x_velocity = (qpos[:, 0] - before) / self.dt
        obs = np.concatenate([qpos[:, 1:], np.clip(qvel, -VELOCITY_CLIP, VELOCITY_CLIP)], axis=1)
        healthy = self.healthy(qpos, qvel)
        forward = env._forward_reward_weight * x_velocity
        reward = (forward + healthy * env._healthy_reward) - _control_cost(env._ctrl_cost_weight, act)
        terminated = ~healthy & bool(env._terminate_when_unhealthy)
        return obs, reward, terminated


class _Hopper(_Planar):
    classes = ("HopperEnv",)

    def healthy(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        env = self.env
        z, angle = qpos[:, 1], qpos[:, 2]
        state = np.concatenate([qpos, qvel], axis=1)[:, 2:]
        min_state, max_state = env._healthy_state_range
        min_z, max_z = env._healthy_z_range
        min_angle, max_angle = env._healthy_angle_range
        ok = np.all((min_state < state) & (state < max_state), axis=1)
        return ok & (min_z < z) & (z < max_z) & (min_angle < angle) & (angle < max_angle)


class _Walker2d(_Planar):
    classes = ("Walker2dEnv",)

    def healthy(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        env = self.env
        z, angle = qpos[:, 1], qpos[:, 2]
        min_z, max_z = env._healthy_z_range
        min_angle, max_angle = env._healthy_angle_range
        return (min_z < z) & (z < max_z) & (min_angle < angle) & (angle < max_angle)


class _Ant(_Kernel):
    classes = ("AntEnv", "AntV2LayoutEnv")

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        if not env._exclude_current_positions_from_observation:
            raise NotImplementedError("observations with the x/y position")
        self.body = env.data.body(env._main_body).id
        self.cfrc = bool(env._include_cfrc_ext_in_observation)
        self.pad = env.observation_space.shape[0] - (env.model.nq - 2 + env.model.nv + (env.data.cfrc_ext[1:].size if self.cfrc else 0))

    def before(self, datas: Sequence[Any]) -> np.ndarray:
        return np.array([d.xpos[self.body, :2] for d in datas])

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.env
        qpos, qvel = _qpos(datas), _qvel(datas)
        xy = np.array([d.xpos[self.body, :2] for d in datas])
        x_velocity = ((xy - before) / self.dt)[:, 0]
        lo, hi = env._contact_force_range
        forces = np.clip(np.array([d.cfrc_ext for d in datas]), lo, hi)  # (k, nbody, 6)
        parts = [qpos[:, 2:], qvel]
        if self.cfrc:
            parts.append(forces[:, 1:].reshape(len(datas), -1))
        obs = self.padded(np.concatenate(parts, axis=1))
        state = np.concatenate([qpos, qvel], axis=1)
        min_z, max_z = env._healthy_z_range
        healthy = np.isfinite(state).all(axis=1) & (min_z <= qpos[:, 2]) & (qpos[:, 2] <= max_z)
        contact_cost = env._contact_cost_weight * np.sum(np.square(forces).reshape(len(datas), -1), axis=1)
        costs = _control_cost(env._ctrl_cost_weight, act) + contact_cost
        reward = (x_velocity * env._forward_reward_weight + healthy * env._healthy_reward) - costs
        terminated = ~healthy & bool(env._terminate_when_unhealthy)
        return obs, reward, terminated


class _HalfCheetah(_Kernel):
    classes = ("HalfCheetahEnv",)

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        if not env._exclude_current_positions_from_observation:
            raise NotImplementedError("observations with the x position")

    def before(self, datas: Sequence[Any]) -> np.ndarray:
        return np.array([d.qpos[0] for d in datas])

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.env
        qpos, qvel = _qpos(datas), _qvel(datas)
        x_velocity = (qpos[:, 0] - before) / self.dt
        obs = np.concatenate([qpos[:, 1:], qvel], axis=1)
        reward = env._forward_reward_weight * x_velocity - _control_cost(env._ctrl_cost_weight, act)
        return obs, reward, np.zeros(len(datas), dtype=bool)


class _InvertedPendulum(_Kernel):
    classes = ("InvertedPendulumEnv",)

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        obs = np.concatenate([_qpos(datas), _qvel(datas)], axis=1)
        terminated = ~np.isfinite(obs).all(axis=1) | (np.abs(obs[:, 1]) > 0.2)
        return obs, (~terminated).astype(np.float64), terminated


class _Reacher(_Kernel):
    classes = ("ReacherEnv", "ReacherV2LayoutEnv")

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.fingertip = env.data.body("fingertip").id
        self.target = env.data.body("target").id
        self.pad = env.observation_space.shape[0] - 10

    def after(self, datas: Sequence[Any], before: np.ndarray | None, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.env
        qpos, qvel = _qpos(datas), _qvel(datas)
        vec = np.array([d.xpos[self.fingertip] for d in datas]) - np.array([d.xpos[self.target] for d in datas])
        theta = qpos[:, :2]
        obs = self.padded(np.concatenate([np.cos(theta), np.sin(theta), qpos[:, 2:], qvel[:, :2], vec[:, :2]], axis=1))
        dist = np.array([np.linalg.norm(v) for v in vec])  # a BLAS dot per row, as Gymnasium computes it
        reward_dist = -dist * env._reward_dist_weight
        reward_ctrl = -np.square(act).sum(axis=1) * env._reward_control_weight
        return obs, reward_dist + reward_ctrl, np.zeros(len(datas), dtype=bool)


KERNELS: tuple[type[_Kernel], ...] = (_Hopper, _Walker2d, _Ant, _HalfCheetah, _InvertedPendulum, _Reacher)


def kernel_for(env: Any) -> type[_Kernel] | None:
    """The kernel that steps the unwrapped Gymnasium env ``env`` exactly, or None (step it through Gymnasium)."""
    if getattr(env, "render_mode", None) is not None or not isinstance(getattr(env, "data", None), mujoco.MjData):
        return None
    name = type(env).__name__
    for kernel in KERNELS:
        if name in kernel.classes:
            return kernel
    return None


class BatchPhysics:
    """Steps the rows of a batch of episodes of one task, each row its own unwrapped Gymnasium env.

    Args:
        envs: one unwrapped Gymnasium env per row, all of the same task (the arenas' ``task_env``).
    """

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = list(envs)
        if not self.envs:
            raise ValueError("BatchPhysics needs at least one env")
        kernel = kernel_for(self.envs[0])
        self.kernel: _Kernel | None = None
        if kernel is not None and all(type(e) is type(self.envs[0]) for e in self.envs):
            try:
                self.kernel = kernel(self.envs[0])
            except NotImplementedError:
                self.kernel = None
        if self.kernel is not None:
            self._datas = [e.data for e in self.envs]
            self._models = [e.model for e in self.envs]
            self._frame_skip = int(self.envs[0].frame_skip)

    @property
    def vectorised(self) -> bool:
        """Whether the rows step through a kernel (else through Gymnasium's ``step``, row by row)."""
        return self.kernel is not None

    def step(self, rows: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step rows ``rows`` (indices) with actions ``act`` (k, M) float64, already in the action bounds.

        Returns:
            ``(obs (k, N) float64, reward (k,) float64, terminated (k,) bool)``, as Gymnasium's ``step`` of each
            row's env would return them.
        """
        if self.kernel is None:
            out = [self.envs[i].step(a) for i, a in zip(rows, act)]
            obs = np.array([np.asarray(o[0], dtype=np.float64) for o in out]).reshape(len(rows), -1)
            return obs, np.array([float(o[1]) for o in out]), np.array([bool(o[2]) for o in out])
        datas = [self._datas[i] for i in rows]
        before = self.kernel.before(datas)
        fs = self._frame_skip
        for i, d, a in zip(rows, datas, act):
            m = self._models[i]
            d.ctrl[:] = a
            mujoco.mj_step(m, d, nstep=fs)
            # Gymnasium computes cacc, cfrc_int and cfrc_ext after every step (gym issue 1541).
            mujoco.mj_rnePostConstraint(m, d)
        return self.kernel.after(datas, before, act)
