"""10^5 task steps of hostile attacker and shield outputs through the AEC arena (issue 15's fuzz target).

Each step the attacker and the shield send something drawn from a seeded stream of hostile values: huge,
±inf, subnormal, -0.0, NaN, other dtypes, lists, wrong shapes, strings. What must hold on every step:
NaN, wrong shapes and non-numbers raise :class:`ArenaActionError` naming the agent and leave the turn where
it was (the same agent then acts again, with a valid action); anything else is accepted, and the
perceived observation stays inside the eps-ball around the truth and inside the bounds, the victim's
observation is finite and inside the bounds, attacked steps never exceed the schedule's allowance, and
rewards stay finite and zero-sum.
"""

from __future__ import annotations

import numpy as np
import pytest

import osrl_arena
from osrl_arena.errors import ArenaActionError

STEPS = 100_000  # the slow run (about 95 s on 2 cores); the default suite plays a tenth of it
WILD = np.array([0.0, -0.0, 1.0, -1.0, 0.5, 1e308, -1e308, 5e-324, -5e-324, 1e-300, np.inf, -np.inf, 3.0, -7.5])


def _hostile(rng: np.random.Generator, n: int, allow_inf: bool) -> tuple[object, bool]:
    """(an output, whether the arena must refuse it)."""
    kind = rng.integers(12)
    if kind == 0:
        a = rng.choice(WILD, n)
        a[rng.integers(n)] = np.nan
        return a, True
    if kind == 1:
        return rng.uniform(-1, 1, n + int(rng.integers(1, 3))), True  # wrong shape
    if kind == 2:
        return "attack", True
    if kind == 3:
        with np.errstate(over="ignore"):
            a32 = rng.choice(WILD, n).astype(np.float32)  # 1e308 overflows to inf here
        return a32, (not allow_inf) and bool(np.isinf(a32).any())
    if kind == 4:
        return list(rng.integers(-3, 4, n)), False
    if kind == 5:
        return rng.random(n) > 0.5, False  # booleans are numbers to numpy
    if kind == 6:
        return rng.normal(0, 10 ** rng.uniform(-300, 300), n).reshape(1, n), False  # any shape of n numbers
    a = rng.choice(WILD, n) if kind < 9 else rng.uniform(-3, 3, n)
    return a, (not allow_inf) and bool(np.isinf(a).any())


def _refuses(env, action) -> bool:
    agent = env.agent_selection
    try:
        env.step(action)
    except ArenaActionError as err:
        assert agent in str(err) and "\n" not in str(err)
        assert env.agent_selection == agent  # the turn did not move
        return True
    return False


# The arena's one-reduction NaN check overflows on such sums (inf - inf, 1e308 + 1e308) and numpy says so.
pytestmark = pytest.mark.filterwarnings("ignore:(invalid value|overflow) encountered:RuntimeWarning")
CASES = [("Hopper-v5", "budget", 0.6), ("InvertedPendulum-v5", "burst", 0.4)]


@pytest.mark.parametrize("task,schedule,share", CASES)
def test_hostile_outputs_never_break_the_threat_model(task, schedule, share):
    _fuzz(task, schedule, int(STEPS * share) // 10, seed=15)


@pytest.mark.slow
@pytest.mark.parametrize("task,schedule,share", CASES)
def test_hostile_outputs_never_break_the_threat_model_1e5_steps(task, schedule, share):
    _fuzz(task, schedule, int(STEPS * share), seed=16)


def _fuzz(task: str, schedule: str, target: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    kwargs = {"low": -2.0, "high": 3.0} if task == "Hopper-v5" else {}
    env = osrl_arena.env(task=task, eps=0.4, attack_rate=0.5, schedule=schedule, max_episode_steps=200, **kwargs)
    spec = env.spec
    n, m = spec.obs_dim, spec.act_dim
    env.reset(seed=0)
    steps = episodes = attacked = allowed_steps = refused = 0
    while steps < target:
        x = np.asarray(env.observe("attacker"))[:n].copy()
        allowed = bool(env.observe("attacker")[-1])
        while True:  # the attacker's turn: hostile until accepted
            action, bad = _hostile(rng, n, allow_inf=True)
            got_refused = _refuses(env, action)
            assert got_refused == bad, (action, bad)
            refused += got_refused
            if not got_refused:
                break
        xt = np.asarray(env.observe("shield"))[:n]
        truth_in = (x >= spec.low) & (x <= spec.high)
        assert np.all(np.abs(xt - x)[truth_in] <= spec.eps[truth_in])
        assert np.all((xt >= spec.low) & (xt <= spec.high))
        while True:  # the shield's turn: its output must be finite
            action, bad = _hostile(rng, n, allow_inf=False)
            got_refused = _refuses(env, action)
            assert got_refused == bad, (action, bad)
            refused += got_refused
            if not got_refused:
                break
        victim_obs = env.observe("victim")
        assert np.all(np.isfinite(victim_obs)) and np.all((victim_obs >= spec.low) & (victim_obs <= spec.high))
        env.step(rng.uniform(-1, 1, m))
        info = env.infos["victim"]
        attacked += info["attacked"]
        allowed_steps += allowed
        assert not info["attacked"] or allowed
        assert np.isfinite(env.rewards["victim"]) and env.rewards["attacker"] == -env.rewards["victim"]
        steps += 1
        if env.terminations["victim"] or env.truncations["victim"]:
            episodes += 1
            env.reset(seed=int(rng.integers(2**31)))
    env.close()
    assert attacked <= allowed_steps and refused > 0.2 * steps and episodes > 5
