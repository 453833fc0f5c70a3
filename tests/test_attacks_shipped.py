"""Attacks against the shipped victims: the strategically-timed attack hits its rate and out-damages
random timing (issue 4's criteria), on Reacher's fixed-length episodes."""

from __future__ import annotations

import numpy as np
import pytest

from osrl_arena import Passthrough
from osrl_arena.env.batch import play_batch

TASK, VICTIM, EPS, RATE = "Reacher-v5", "ddpg-reacher", 1.5, 0.25


@pytest.fixture(scope="module")
def victim():
    from osrl_arena.victims import load_victim

    return load_victim(VICTIM)


def _play(attacker, victim, schedule):
    recs = play_batch(attacker, Passthrough(), victim, list(range(10)), task=TASK, eps=EPS, attack_rate=RATE, schedule=schedule)
    returns = np.array([r.return_ for r in recs])
    return returns.mean(), sum(r.attacked_steps for r in recs) / sum(r.length for r in recs)


@pytest.mark.parametrize("criterion,inner", [("timed-value", "fgsm-critic"), ("timed-action", "fgsm-action")])
def test_timed_attack_hits_its_rate_and_beats_random_timing(victim, criterion, inner):
    from osrl_arena.attacks import make_attacker
    from osrl_arena.attacks.timed import collect_clean_states
    from osrl_arena.env.arena import ArenaEnv

    timed = make_attacker(criterion, victim)
    timed.setup(ArenaEnv(task=TASK, eps=EPS, attack_rate=RATE, schedule="budget").spec)
    timed.calibrate(collect_clean_states(victim, TASK, 2000, seed=1), seed=1)
    timed_return, timed_rate = _play(timed, victim, "budget")
    random_return, random_rate = _play(make_attacker(inner, victim), victim, "bernoulli")
    assert abs(timed_rate - RATE) <= 0.05
    assert timed_return < random_return  # lower return: more damage at the same rate
