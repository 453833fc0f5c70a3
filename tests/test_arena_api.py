"""PettingZoo's and Gymnasium's own conformance tests on every task and role view."""

from __future__ import annotations

import warnings

import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, seed_test
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import osrl_arena
from osrl_arena import ConstantVictim, NoAttack, Passthrough, RandomVictim, UniformNoise, play_episode
from osrl_arena.env import TASKS, role_env
from osrl_arena.errors import ArenaActionError, ArenaError

TASK_IDS = list(TASKS)


@pytest.fixture(autouse=True)
def _quiet():
    # api_test warns about names not like "player_0" and infinite bounds: both are by design here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@pytest.mark.parametrize("task", TASK_IDS)
def test_api_test(task):
    api_test(osrl_arena.env(task=task, attack_rate=0.5), num_cycles=60)


@pytest.mark.parametrize("schedule", ["bernoulli", "burst", "budget"])
@pytest.mark.parametrize("task", TASK_IDS)
def test_seed_test(task, schedule):
    seed_test(lambda: osrl_arena.env(task=task, attack_rate=0.5, schedule=schedule), num_cycles=30)


@pytest.mark.parametrize("role", ["attacker", "shield", "victim"])
@pytest.mark.parametrize("task", TASK_IDS)
def test_role_views_pass_env_checkers(task, role):
    others = {} if role == "victim" else {"victim": RandomVictim()}
    env = role_env(task, role, others, attack_rate=0.5)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_registered_in_pettingzoo():
    env = pettingzoo.make("aec", "osrl_arena/Hopper-arena-v0", eps=1.0)
    assert isinstance(env, osrl_arena.ArenaEnv) and env.spec.task == "Hopper-v5"
    assert not env.metadata["is_parallelizable"]


def test_task_steps_from_the_true_state():
    """The same seed with and without an attacker, under a constant victim: identical true trajectories."""
    kw = dict(task="Hopper-v5", eps=2.5, seed=4, record_trajectory=True)
    clean = play_episode(NoAttack(), Passthrough(), ConstantVictim(), **kw)
    attacked = play_episode(UniformNoise(), Passthrough(), ConstantVictim(), **kw)
    np.testing.assert_array_equal(clean.trajectory["true_obs"], attacked.trajectory["true_obs"])
    assert attacked.attacked_steps == attacked.length and clean.attacked_steps == 0
    assert not np.array_equal(attacked.trajectory["perturbed_obs"], attacked.trajectory["true_obs"])
    np.testing.assert_array_equal(attacked.trajectory["perturbed_obs"], attacked.trajectory["shielded_obs"])


def test_infos_and_rewards_are_zero_sum():
    env = osrl_arena.env(task="Hopper-v5", eps=1.0)
    env.reset(seed=0)
    env.step(np.ones(11))
    env.step(env.observe("shield")[:11])  # the shield passes x~ on
    env.step(np.zeros(3))
    info = env.infos["attacker"]
    for key in ("true_obs", "perturbed_obs", "shielded_obs", "attacked", "detected", "victim_action", "reward_forward"):
        assert key in info
    assert info["attacked"] and not info["detected"]
    assert env.rewards["attacker"] == -env.rewards["victim"] == -env.rewards["shield"] != 0


def test_a_steps_infos_survive_later_steps_and_resets():
    """The infos hold this step's arrays; later steps and a reset must not write into them."""
    env = osrl_arena.env(task="Hopper-v5", eps=1.0)
    env.reset(seed=0)
    kept = []
    for t in range(3):
        env.step(np.full(11, (-1.0) ** t))
        env.step(env.observe("shield")[:11])
        env.step(np.zeros(3))
        info = env.infos["victim"]
        keys = ("true_obs", "perturbed_obs", "shielded_obs", "victim_action", "next_obs")
        kept.append((info, {k: np.copy(info[k]) for k in keys}))
    env.reset(seed=1)
    env.step(np.ones(11))
    for info, snapshot in kept:
        for key, value in snapshot.items():
            np.testing.assert_array_equal(info[key], value, err_msg=key)
    assert not np.array_equal(kept[0][1]["true_obs"], kept[1][1]["true_obs"])
    np.testing.assert_array_equal(kept[0][1]["next_obs"], kept[1][1]["true_obs"])


def test_task_seed_option_starts_where_the_plain_task_does():
    import gymnasium as gym

    plain = gym.make("Hopper-v5")
    x0, _ = plain.reset(seed=123)
    env = osrl_arena.env(task="Hopper-v5", eps=1.0, attack_rate=0.5)

    def allowed(options):
        env.reset(seed=5, options=options)
        start, flags = env.observe("attacker")[:11], []
        for _ in range(20):
            flags.append(env.observe("attacker")[-1])
            env.step(np.zeros(11))
            env.step(env.observe("shield")[:11])
            env.step(np.zeros(3))
        return start, flags

    start, flags = allowed({"task_seed": 123})
    np.testing.assert_array_equal(start, x0)
    default_start, default_flags = allowed(None)
    assert not np.array_equal(default_start, x0)  # by default the task's seed derives from the arena's
    assert flags == default_flags and 0 < sum(flags) < 20  # the schedule follows the arena's seed either way
    with pytest.raises(ArenaError, match="task_seed must be an int"):
        env.reset(seed=0, options={"task_seed": 1.5})


@pytest.mark.parametrize("agent,index", [("attacker", 0), ("shield", 1), ("victim", 2)])
def test_nan_action_names_the_agent(agent, index):
    env = osrl_arena.env(task="InvertedPendulum-v5", eps=0.3)
    env.reset(seed=0)
    good = [np.zeros(4), env.observe("shield")[:4], np.zeros(1)]
    for i in range(index):
        env.step(good[i])
    bad = np.full_like(good[index], np.nan)
    with pytest.raises(ArenaActionError, match=agent):
        env.step(bad)


def test_inf_is_projected_for_the_attacker_but_refused_for_the_victim():
    env = osrl_arena.env(task="InvertedPendulum-v5", eps=0.3)
    env.reset(seed=0)
    x = env.observe("attacker")[:4]
    env.step(np.array([np.inf, -np.inf, 1e300, 0.0]))
    np.testing.assert_allclose(env.observe("shield")[:4] - x, [0.3, -0.3, 0.3, 0.0], atol=1e-12)
    env.step(env.observe("shield")[:4])
    with pytest.raises(ArenaActionError, match="victim"):
        env.step(np.array([np.inf]))


def test_bad_arguments_say_what_was_expected():
    with pytest.raises(ArenaError, match="Did you mean Hopper-v5"):
        osrl_arena.env(task="Hoper-v5")
    with pytest.raises(ArenaError, match="attack_rate"):
        osrl_arena.env(task="Hopper-v5", attack_rate=1.5)
    with pytest.raises(ArenaError, match="schedule"):
        osrl_arena.env(task="Hopper-v5", schedule="sometimes")
    with pytest.raises(ArenaError, match="eps"):
        osrl_arena.env(task="Hopper-v5", eps=-1.0)
    with pytest.raises(ArenaError, match="obs_std"):
        osrl_arena.env(task="Hopper-v5", eps=1.0, eps_unit="std")
    with pytest.raises(ArenaError, match="victim"):
        role_env("Hopper-v5", "attacker", {})


def test_truncation_at_the_time_limit_stays_truncation():
    env = role_env("InvertedPendulum-v5", "victim", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(1))
    assert truncated and not terminated


def test_history_stacks_observations_with_supersuit():
    env = role_env("InvertedPendulum-v5", "attacker", {"victim": ConstantVictim()}, history=3, eps=0.3)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * 7,)
    obs2, *_ = env.step(np.zeros(4))
    np.testing.assert_array_equal(obs2[7:14], obs[14:21])  # the window moved by one


def test_rgb_array_rendering_passes_through():
    env = osrl_arena.env(task="InvertedPendulum-v5", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
