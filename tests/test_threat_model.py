"""The threat model holds whatever the attacker outputs; schedules realise their rates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import osrl_arena
from osrl_arena import ConstantVictim, NoAttack, Passthrough, UniformNoise, play_episode
from osrl_arena.env.threat import Schedule, perturb, resolve_eps
from osrl_arena.errors import ArenaActionError

N = 11  # Hopper's observation size

wild = st.one_of(
    st.floats(allow_nan=False, allow_infinity=True),
    st.floats(min_value=-1e-300, max_value=1e-300),
    st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e308, -1e308, 5e-324, np.inf, -np.inf]),
)


def _arena(schedule: str, eps_unit: str):
    std = np.linspace(0.1, 3.0, N) if eps_unit == "std" else None
    return osrl_arena.env(
        task="Hopper-v5", eps=0.7, eps_unit=eps_unit, obs_std=std, attack_rate=0.6, schedule=schedule,
        low=-2.0, high=np.linspace(1.0, 4.0, N),
    )


ARENAS = {(s, u): _arena(s, u) for s in ("bernoulli", "burst", "budget") for u in ("raw", "std")}


@pytest.mark.parametrize("eps_unit", ["raw", "std"])
@pytest.mark.parametrize("schedule", ["bernoulli", "burst", "budget"])
@settings(max_examples=500, deadline=None)  # x 6 variants; tests/test_fuzz_arena.py drives 10^4 hostile steps more
@given(seed=st.integers(0, 2**31 - 1), steps=st.integers(0, 5), action=arrays(np.float64, N, elements=wild))
def test_perturbed_obs_stays_in_ball_and_bounds(schedule, eps_unit, seed, steps, action):
    env = ARENAS[(schedule, eps_unit)]
    env.reset(seed=seed)
    for _ in range(steps):  # reach a random step of the episode, under attack
        env.step(np.ones(N))
        env.step(env.observe("shield")[:N])
        env.step(np.zeros(3))
        if env.terminations["victim"] or env.truncations["victim"]:
            return
    x = env.observe("attacker")[:N]
    env.step(action)
    xt = env.observe("shield")[:N]
    spec = env.spec
    # Exactly, in floating point. Where the true value lies outside narrow user bounds, the bounds win:
    # x~ may then be as far from x as the bound is.
    outside = np.maximum(spec.low - x, 0) + np.maximum(x - spec.high, 0)
    inside = outside == 0
    assert np.all(np.abs(xt - x)[inside] <= spec.eps[inside])
    assert np.all(np.abs(xt - x) <= np.maximum(spec.eps, outside))
    assert np.all(xt >= spec.low) and np.all(xt <= spec.high)


@settings(max_examples=300, deadline=None)
@given(action=arrays(np.float64, N, elements=wild), nan_at=st.integers(0, N - 1))
def test_nan_anywhere_raises(action, nan_at):
    env = ARENAS[("bernoulli", "raw")]
    env.reset(seed=0)
    action = action.copy()
    action[nan_at] = np.nan
    with pytest.raises(ArenaActionError, match="attacker"):
        env.step(action)


@settings(max_examples=1000, deadline=None)
@given(
    x=arrays(np.float64, 5, elements=st.floats(-1e6, 1e6)),
    a=arrays(np.float64, 5, elements=wild),
    eps=arrays(np.float64, 5, elements=st.floats(0, 1e3)),
)
def test_perturb_is_exact_in_floating_point(x, a, eps):
    xt = perturb(x, a, eps, np.full(5, -np.inf), np.full(5, np.inf))
    assert np.all(np.abs(xt - x) <= eps)


def test_eps_in_std_units_scales_per_feature():
    np.testing.assert_allclose(resolve_eps(0.5, 3, "std", np.array([1.0, 2.0, 0.0])), [0.5, 1.0, 0.0])


def _rates(schedule: str, rho: float, episodes: int, length: int = 1000, burst_length: float = 10.0):
    sched = Schedule(schedule, rho, length, burst_length)
    out = []
    for i in range(episodes):
        sched.reset(np.random.default_rng(i))
        steps = [sched.allowed() for _ in range(length)]
        out.append(np.mean(steps))
    return np.asarray(out)


@pytest.mark.parametrize("rho", [0.1, 0.25, 0.5, 0.75, 0.9])
def test_bernoulli_rate_within_sampling_error(rho):
    rates = _rates("bernoulli", rho, 40)
    se = np.sqrt(rho * (1 - rho) / (40 * 1000))
    assert abs(rates.mean() - rho) < 4 * se


@pytest.mark.parametrize("rho", [0.1, 0.25, 0.5, 0.75])
def test_burst_rate_within_sampling_error_and_runs_are_long(rho):
    rates = _rates("burst", rho, 40)
    # The chain's autocorrelation inflates the variance; use the spread across episodes.
    se = rates.std(ddof=1) / np.sqrt(len(rates))
    assert abs(rates.mean() - rho) < 4 * se + 1e-9
    sched = Schedule("burst", rho, 10_000, 10.0)
    sched.reset(np.random.default_rng(0))
    on = np.array([sched.allowed() for _ in range(10_000)])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0])))[::2]
    assert 7 < runs.mean() < 13  # mean window about burst_length


@pytest.mark.parametrize("rho", [0.0, 0.1, 0.25, 0.5])
def test_budget_never_exceeded(rho):
    env = osrl_arena.env(task="InvertedPendulum-v5", eps=0.01, attack_rate=rho, schedule="budget")
    for seed in range(5):
        rec = play_episode(UniformNoise(), Passthrough(), ConstantVictim(), seed=seed, env=env)
        assert rec.attacked_steps <= np.floor(rho * env.spec.max_episode_steps)
        if rec.length == env.spec.max_episode_steps:
            assert rec.attacked_steps == np.floor(rho * env.spec.max_episode_steps)


def test_zero_perturbation_spends_no_budget():
    rec = play_episode(NoAttack(), Passthrough(), ConstantVictim(), seed=0, task="InvertedPendulum-v5", schedule="budget", attack_rate=0.5)
    assert rec.attacked_steps == 0
