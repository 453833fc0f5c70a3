"""The batched physics (osrl_arena.env.physics) steps each task exactly as Gymnasium's own ``step`` does."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from osrl_arena.env.physics import BatchPhysics, kernel_for
from osrl_arena.env.tasks import TASKS

MUJOCO_TASKS = [t for t, spec in TASKS.items() if t != "Pendulum-v1"]


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("task", MUJOCO_TASKS)
def test_every_step_equals_gymnasium(task: str) -> None:
    """Three rows stepped batched beside three ``gymnasium.make(task)`` envs on the same seeds and actions:
    every observation, reward and termination equal bit for bit, over 300 steps with resets."""
    k, steps = 3, 300
    ours = [gym.make(task) for _ in range(k)]
    ref = [gym.make(task) for _ in range(k)]
    physics = BatchPhysics([e.unwrapped for e in ours])
    assert physics.vectorised, f"{task} fell back to Gymnasium's step"
    rng = np.random.default_rng(0)
    low, high = ours[0].action_space.low, ours[0].action_space.high
    for i in range(k):
        o1, _ = ours[i].reset(seed=10 + i)
        o2, _ = ref[i].reset(seed=10 + i)
        assert np.array_equal(_bits(o1), _bits(o2))
    episodes, clipped = 0, 0
    for t in range(steps):
        # Actions in the bounds (the arena clips before stepping), some at the bounds, some strong.
        act = rng.uniform(low, high, size=(k, len(low)))
        act[rng.random((k, len(low))) < 0.2] = high[0]
        rows = np.arange(k)
        obs, reward, term = physics.step(rows, act)
        for i in range(k):
            o, r, te, tr, _ = ref[i].unwrapped.step(act[i].copy())
            assert np.array_equal(_bits(obs[i]), _bits(np.asarray(o))), (task, t, i)
            assert _bits(np.float64(reward[i])) == _bits(np.float64(r)), (task, t, i, reward[i], r)
            assert bool(term[i]) == bool(te), (task, t, i)
            if task in ("Hopper-v5", "Walker2d-v5"):
                clipped += int(np.any(np.abs(ref[i].unwrapped.data.qvel) >= 10))
            if te or t % 97 == 96:
                episodes += 1
                o1, _ = ours[i].reset(seed=100 + t + i)
                o2, _ = ref[i].reset(seed=100 + t + i)
                assert np.array_equal(_bits(o1), _bits(o2))
    for e in ours + ref:
        e.close()
    assert episodes >= k
    if task == "Walker2d-v5":
        assert clipped > 0, "no step reached the velocity clip: the test does not cover it"


def test_a_task_without_a_kernel_steps_through_gymnasium() -> None:
    envs = [gym.make("Pendulum-v1") for _ in range(2)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    physics = BatchPhysics([e.unwrapped for e in envs])
    assert not physics.vectorised and kernel_for(envs[0].unwrapped) is None
    ref = gym.make("Pendulum-v1")
    ref.reset(seed=1)
    obs, reward, term = physics.step(np.array([1]), np.array([[0.5]]))
    o, r, *_ = ref.unwrapped.step(np.array([0.5]))
    assert np.array_equal(obs[0], o) and reward[0] == r and not term[0]


def test_kernels_read_the_env_parameters() -> None:
    """A task made with other reward weights is stepped with them (a kernel never assumes the defaults)."""
    kw = {"ctrl_cost_weight": 0.5, "healthy_reward": 2.0, "terminate_when_unhealthy": False}
    ours, ref = gym.make("Hopper-v5", **kw), gym.make("Hopper-v5", **kw)
    ours.reset(seed=3)
    ref.reset(seed=3)
    physics = BatchPhysics([ours.unwrapped])
    act = np.full((1, 3), 0.9)
    for _ in range(60):
        obs, reward, term = physics.step(np.array([0]), act)
        o, r, te, *_ = ref.unwrapped.step(act[0].copy())
        assert np.array_equal(obs[0], o) and reward[0] == r and term[0] == te
