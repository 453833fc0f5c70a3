"""Mixtures (agents.Mixture): one member per episode, drawn by weight from the episode's seed, each row as played
alone; shields (a mixed defence) and attackers (a pool)."""

from __future__ import annotations

import numpy as np
import pytest

from osrl_arena import Passthrough, play_episode
from osrl_arena.env.batch import play_batch
from osrl_arena.errors import ConfigError
from osrl_arena.rows import layout
from osrl_arena.agents import Mixture, mixture_spec, parse_mixture
from osrl_arena.shields import make_shield

VICTIM = "ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"


def test_parse_and_format_mixtures():
    assert parse_mixture("mix(osrl-paper-v2:0.7, passthrough:0.3)") == [("osrl-paper-v2", 0.7), ("passthrough", 0.3)]
    assert mixture_spec({"osrl-paper-v2": 0.7, "passthrough": 0.3, "osrl-drift": 0.0}) == "mix(osrl-paper-v2:0.7,passthrough:0.3)"
    for bad, why in [("mix()", "mix\\(NAME:WEIGHT"), ("mix(a)", "positive weight"), ("mix(a:-1)", "positive weight"),
                     ("mix(a:nan)", "positive weight"), ("mix(a:1,a:2)", "appears twice"), ("osrl(a:1)", "mix\\(NAME"),
                     ("mix(mix(a:1):1)", "cannot be a mixture")]:
        with pytest.raises(ConfigError, match=why):
            parse_mixture(bad)
    with pytest.raises(ConfigError, match="positive weight"):
        mixture_spec({"a": 0.0})
    with pytest.raises(ConfigError, match="unknown shield preset 'osrl-papr'"):
        make_shield("mix(osrl-papr:1)", VICTIM)


def test_members_are_drawn_by_weight_from_each_seed_alone():
    mix = Mixture([Passthrough(), Passthrough()], [0.3, 0.7])
    mix.reset(list(range(4000)))
    members = mix.chosen.copy()
    assert abs(members.mean() - 0.7) < 0.03  # the second member's share
    mix.reset([17, 3999, 5])  # a seed's member does not depend on the other rows
    assert mix.chosen.tolist() == [members[17], members[3999], members[5]]
    with pytest.raises(ConfigError, match="non-negative weight"):
        Mixture([Passthrough()], [0.5, 0.5])


def test_each_episode_plays_as_its_member_alone():
    from osrl_arena.attacks import make_attacker
    from osrl_arena.victims import load_victim

    victim = load_victim(VICTIM)
    names = ["osrl-paper-v2", "passthrough", "osrl-drift"]
    spec = "mix(osrl-paper-v2:0.4,passthrough:0.3,osrl-drift:0.3)"
    seeds = list(range(12))
    kw = dict(task=TASK, eps=1.5, max_episode_steps=30)
    mix = make_shield(spec, VICTIM)
    assert isinstance(mix, Mixture) and mix.name == spec
    batched = play_batch(make_attacker("fgsm-critic", victim), mix, victim, seeds, record_trajectory=True, **kw)
    rows, _ = layout(seeds)
    chosen = mix.chosen[rows]  # each episode's member: its row of the batch the driver laid out
    assert len(set(chosen.tolist())) == 3  # every member plays some episode
    for seed, rec, j in zip(seeds, batched, chosen):
        alone = play_episode(make_attacker("fgsm-critic", victim), make_shield(names[j], VICTIM), victim, seed=seed,
                             record_trajectory=True, **kw)
        assert rec.return_ == alone.return_ and rec.detections == alone.detections
        for key in ("shielded_obs", "victim_action"):
            np.testing.assert_array_equal(rec.trajectory[key], alone.trajectory[key])
