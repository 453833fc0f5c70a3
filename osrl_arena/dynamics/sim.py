"""The exact transition model: the task's own MuJoCo model, stepped from the state the observation gives.

On the arena's MuJoCo tasks the observation determines the simulator state up to what the dynamics ignore
(the root's x, or x and y, position: the floor is a plane, so the motion does not depend on them), so
``f(x, a)`` can be computed rather than learned: rebuild ``qpos``/``qvel`` from ``x`` (root x/y = 0), set
``ctrl = a``, take the task's ``frame_skip`` MuJoCo steps and read the observation back with the task's own
``_get_obs`` (so SA_DDPG's layouts, :mod:`osrl_arena.env.layouts`, come out as the task shows them). This is
the model of the paper's Sec. 3.3 "if the environment dynamics f represents the exact dynamics model": an
OSRL shield with it detects what its threshold lets it and replaces what it detects with the truth (a
digital twin), the most an OSRL-style shield can do.

=====================  =======================================================================================
task (physics)         the state from the observation x
=====================  =======================================================================================
InvertedPendulum-v5    qpos = x[:2], qvel = x[2:4] (the whole state)
Hopper-v5, Walker2d-v5 qpos = (0, x[:nq-1]), qvel = x[nq-1:]; **the observation clips qvel to [-10, 10]**
HalfCheetah-v5         qpos = (0, x[:nq-1]), qvel = x[nq-1:]
Ant-v5                 qpos = (0, 0, x[:13]), qvel = x[13:27]; what follows (contact forces, or
                       ``sa_ddpg/Ant-v5``'s 84 zeros) is a function of the state and is not read
Reacher-v5             qpos = (atan2(sin, cos) of both joints, target x, y), qvel = (x[6:8], 0, 0) (the
                       target never moves); ``sa_ddpg/Reacher-v5``'s last 0 is not read
=====================  =======================================================================================

Where it is inexact, and says so (:meth:`SimDynamics.inexact`). Hopper's and Walker2d's observations clip
each velocity at +-10: a row whose observed velocity sits at the bound (:meth:`SimDynamics.clipped`) was
reconstructed from the clipped value, so its prediction is off by whatever the true velocity exceeded the
bound by. Reacher's joint angles come from their cos/sin, modulo 2 pi: its second joint (range +-3 rad, a
soft limit) pushed past +-pi reads as the other side of its limit, so a row whose reconstructed angle lies
outside the joint's range is flagged too. Every other row is
exact up to float rounding and the constraint solver's warm start (each row is stepped from a freshly reset
``MjData``, so a row's prediction does not depend on the rows beside it, while the task's own data carries
its solver warm start from step to step; measured on the card). Its 1-step error on held-out data, with and
without clipped rows, is on its card (``osrl-arena train-dynamics --kind sim``).

Not differentiable: ``predict`` steps MuJoCo in float64 numpy and returns a tensor with no graph. Nothing in
the arena differentiates through a shield's dynamics model today (the shield-aware and drift-aware attacks
read the shield's predictions without gradients; the attack that differentiates through a shield,
:mod:`osrl_arena.attacks.through_shield`, does so through a learned shield's policy, which has no dynamics
model); :meth:`SimDynamics.rollout` and ``predict`` refuse a tensor that requires grad in one line, so an
attack written to backpropagate through the model fails where it starts.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from osrl_arena.dynamics.models import DynamicsModel
from osrl_arena.errors import ConfigError

#: Physics (the Gymnasium task a layout variant steps) -> how the observation holds the state.
LAYOUTS = {
    "InvertedPendulum-v5": "full",
    "Hopper-v5": "planar",
    "Walker2d-v5": "planar",
    "HalfCheetah-v5": "planar",
    "Ant-v5": "ant",
    "Reacher-v5": "reacher",
}
#: Tasks whose observation clips the velocities: the bound (gymnasium's hopper_v5/walker2d_v5 ``_get_obs``).
VELOCITY_CLIP = {"Hopper-v5": 10.0, "Walker2d-v5": 10.0}


def _make_env(task: str) -> Any:
    import gymnasium as gym

    from osrl_arena.env.tasks import TASKS, register_layouts

    register_layouts()
    base = TASKS[task].base_task if task in TASKS else task
    if base not in LAYOUTS:
        raise ConfigError(
            f"dynamics kind 'sim' steps a MuJoCo task from its observation; it supports "
            f"{', '.join(sorted(LAYOUTS))} and their sa_ddpg/ layouts, got {task!r}"
        )
    return gym.make(task).unwrapped, base


def physics_sha256(task: str) -> str:
    """sha256 of the task's MuJoCo model file and frame skip: what the ``sim`` model is made of."""
    env, _ = _make_env(task)
    try:
        blob = Path(env.fullpath).read_bytes()
        return hashlib.sha256(blob + f"|frame_skip={env.frame_skip}".encode()).hexdigest()
    finally:
        env.close()


class SimDynamics(DynamicsModel):
    """``SimDynamics(task)``: the exact model of ``task`` (module docstring). ``predict`` takes float64
    (``dtype``) and is batched over rows (one fresh MuJoCo state per row, rows independent: the prediction
    of a row is the same alone as in any batch)."""

    kind = "sim"
    dtype = torch.float64
    rows_independent = True
    differentiable = False

    def __init__(self, task: str, obs_dim: int | None = None, act_dim: int | None = None) -> None:
        env, base = _make_env(task)
        n, m = int(env.observation_space.shape[0]), int(env.action_space.shape[0])
        if (obs_dim is not None and obs_dim != n) or (act_dim is not None and act_dim != m):
            env.close()
            raise ConfigError(f"sim model of {task}: the task has obs {n}, act {m}; the card says {obs_dim}, {act_dim}")
        super().__init__(n, m)
        self.task, self.base_task, self.layout = task, base, LAYOUTS[base]
        self._env = env
        self._data = env.data
        self.frame_skip = int(env.frame_skip)
        self.nq, self.nv = int(env.model.nq), int(env.model.nv)
        bound = VELOCITY_CLIP.get(base)
        #: (N,) bool: the features the observation clips (Hopper/Walker2d velocities), at ``clip_bound``.
        self.clip_features = np.zeros(n, dtype=bool)
        self.clip_bound = float("inf") if bound is None else bound
        if bound is not None:
            self.clip_features[self.nq - 1 : self.nq - 1 + self.nv] = True
        if self.layout == "reacher":  # the two arm joints' ranges (+-inf where unlimited)
            jr = np.asarray(env.model.jnt_range[:2], dtype=np.float64)
            limited = np.asarray(env.model.jnt_limited[:2], dtype=bool)
            self._angle_range = np.where(limited[:, None], jr, np.array([-np.inf, np.inf]))

    def config(self) -> dict:
        return {**super().config(), "task": self.task, "physics_sha256": physics_sha256(self.task)}

    def __getstate__(self) -> dict:  # the MuJoCo env does not pickle; rebuild it from the task
        state = self.__dict__.copy()
        state["_env"] = state["_data"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._env, _ = _make_env(self.task)
        self._data = self._env.data

    def state_from_obs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of one observation (root x/y = 0)."""
        nq, nv = self.nq, self.nv
        if self.layout == "full":
            return x[:nq].copy(), x[nq : nq + nv].copy()
        if self.layout == "planar":
            return np.r_[0.0, x[: nq - 1]], x[nq - 1 : nq - 1 + nv].copy()
        if self.layout == "ant":
            return np.r_[0.0, 0.0, x[: nq - 2]], x[nq - 2 : nq - 2 + nv].copy()
        # reacher: cos(2), sin(2), target (2), joint velocities (2), fingertip - target (2)
        theta = np.arctan2(x[2:4], x[0:2])
        return np.r_[theta, x[4:6]], np.r_[x[6:8], 0.0, 0.0]

    def clipped(self, obs: np.ndarray) -> np.ndarray:
        """(B,) bool: rows whose observation has a clipped feature at its bound."""
        obs = np.asarray(obs, dtype=np.float64)
        if not self.clip_features.any():
            return np.zeros(obs.shape[0], dtype=bool)
        return (np.abs(obs[:, self.clip_features]) >= self.clip_bound).any(axis=1)

    def inexact(self, obs: np.ndarray) -> np.ndarray:
        """(B,) bool: rows whose state the observation does not determine, so the prediction may be off: a
        clipped velocity at its bound (Hopper, Walker2d), or a Reacher joint angle outside its joint's range
        (the angle comes from its cos/sin, known only modulo 2 pi: a joint pushed past +-pi, beyond its +-3 rad
        soft limit, reads as the other side of the limit). Every other row is exact up to rounding."""
        obs = np.asarray(obs, dtype=np.float64)
        bad = self.clipped(obs)
        if self.layout == "reacher":
            theta = np.arctan2(obs[:, 2:4], obs[:, 0:2])
            lo, hi = self._angle_range[:, 0], self._angle_range[:, 1]
            bad = bad | ((theta < lo) | (theta > hi)).any(axis=1)
        return bad

    def step_numpy(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The next observation of every row, float64: (B, N), (B, M) -> (B, N)."""
        import mujoco

        obs, act = np.asarray(obs, dtype=np.float64), np.asarray(act, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or act.shape != (obs.shape[0], self.act_dim):
            raise ValueError(
                f"sim model expects obs (B, {self.obs_dim}) and act (B, {self.act_dim}), got {obs.shape} and {act.shape}"
            )
        env, data, model = self._env, self._data, self._env.model
        out = np.empty_like(obs)
        for i in range(obs.shape[0]):
            if not (np.isfinite(obs[i]).all() and np.isfinite(act[i]).all()):
                out[i] = np.nan
                continue
            qpos, qvel = self.state_from_obs(obs[i])
            mujoco.mj_resetData(model, data)  # no warm start or contact state carried over from another row
            data.qpos[:], data.qvel[:] = qpos, qvel
            data.ctrl[:] = act[i]
            mujoco.mj_step(model, data, nstep=self.frame_skip)
            mujoco.mj_rnePostConstraint(model, data)  # as the task does: cfrc_ext for Ant's contact forces
            out[i] = env._get_obs()
        return out

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        self._check(obs, act)
        if (torch.is_tensor(obs) and obs.requires_grad) or (torch.is_tensor(act) and act.requires_grad):
            raise ConfigError(
                "dynamics kind 'sim' (MuJoCo stepped from the observation) is not differentiable: an attack that "
                "backpropagates through the shield's model cannot use it; pick a learned model (mlp, ensemble, ...)"
            )
        lead = obs.shape[:-1]
        x = np.asarray(obs.detach().cpu().double().numpy()).reshape(-1, self.obs_dim)
        a = np.asarray(act.detach().cpu().double().numpy()).reshape(-1, self.act_dim)
        return torch.as_tensor(self.step_numpy(x, a).reshape(*lead, self.obs_dim), dtype=torch.float64)


def build_sim(config: dict) -> SimDynamics:
    """The sim model of a card's ``model`` config, refusing a card made with other physics (another MuJoCo
    model file or frame skip than the installed Gymnasium's)."""
    try:
        task = str(config["task"])
        model = SimDynamics(task, int(config["obs_dim"]), int(config["act_dim"]))
    except (KeyError, TypeError) as err:
        raise ValueError(f"sim model config {config} lacks or mistypes {err}; expected kind, task, obs_dim, act_dim") from err
    want, have = config.get("physics_sha256"), physics_sha256(task)
    if want is not None and want != have:
        raise ValueError(
            f"the card's sim model of {task} was made with physics sha256 {str(want)[:12]}..., the installed "
            f"Gymnasium's is {have[:12]}...: install the versions of constraints.txt or re-run "
            f"`osrl-arena train-dynamics --kind sim`"
        )
    return model
