"""The batched lockstep engine gives exactly the records of episodes played one by one through the AEC env."""

from __future__ import annotations

import pytest
import torch

from osrl_arena import ConstantVictim, NoAttack, Passthrough, RandomVictim, UniformNoise, play_episode
from osrl_arena.env.play import MIN_ROWS
from osrl_arena.env.batch import play_batch

SEEDS = [11, 3, 7, 25, 1]
KW = dict(task="InvertedPendulum-v5", eps=0.3, attack_rate=0.5, max_episode_steps=150)


def _victim():
    from osrl_arena.victims import load_victim

    try:
        return load_victim("ddpg-invertedpendulum")
    except Exception as err:  # pragma: no cover - the victim ships with the repo
        pytest.skip(f"shipped victim missing: {err}")


def _attackers(victim):
    from osrl_arena.attacks import make_attacker

    return {
        "none": lambda: NoAttack(),
        "uniform": lambda: UniformNoise(),
        "fgsm-critic": lambda: make_attacker("fgsm-critic", victim),
        "fgsm-action": lambda: make_attacker("fgsm-action", victim),
        "pgd-action": lambda: make_attacker("pgd-action", victim, steps=3),
    }


@pytest.mark.parametrize("attacker", ["none", "uniform", "fgsm-critic", "fgsm-action", "pgd-action"])
@pytest.mark.parametrize("schedule", ["bernoulli", "budget"])
def test_batched_rows_equal_aec_rows(attacker, schedule):
    victim = _victim()
    make = _attackers(victim)[attacker]
    kw = dict(KW, schedule=schedule)
    alone = [play_episode(make(), Passthrough(), victim, seed=s, **kw) for s in SEEDS]
    batched = play_batch(make(), Passthrough(), victim, SEEDS, **kw)
    assert [r.seed for r in batched] == SEEDS
    for a, b in zip(alone, batched):
        assert (a.return_, a.length, a.attacked_steps, a.detections, a.terminated) == (
            b.return_, b.length, b.attacked_steps, b.detections, b.terminated
        )
    assert len({r.length for r in batched}) > 1 or attacker == "none"  # rows end at different steps


def test_batch_of_more_than_min_rows():
    seeds = list(range(MIN_ROWS + 3))
    alone = [play_episode(UniformNoise(), Passthrough(), RandomVictim(), seed=s, **KW).return_ for s in seeds]
    batched = [r.return_ for r in play_batch(UniformNoise(), Passthrough(), RandomVictim(), seeds, **KW)]
    assert alone == batched


def test_same_seeds_same_records_and_order_does_not_matter():
    a = play_batch(UniformNoise(), Passthrough(), ConstantVictim(), [1, 2, 3], **KW)
    b = play_batch(UniformNoise(), Passthrough(), ConstantVictim(), [3, 1, 2], **KW)
    assert {r.seed: r.return_ for r in a} == {r.seed: r.return_ for r in b}


def test_sgemm_rows_are_batch_invariant_from_min_rows():
    """The premise of MIN_ROWS on this machine: a row's MLP output and input-gradient do not depend on the
    batch it sits in, once the batch has MIN_ROWS rows or more."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(11, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 3))
    x = torch.randn(64, 11)

    def fwd_grad(batch):
        batch = batch.clone().requires_grad_(True)
        y = net(batch)
        (g,) = torch.autograd.grad(y.pow(2).sum(), batch)
        return y.detach(), g

    ref_y, ref_g = fwd_grad(x)
    for rows in (MIN_ROWS, MIN_ROWS + 1, 33, 50):
        y, g = fwd_grad(x[:rows])
        assert torch.equal(y, ref_y[:rows]) and torch.equal(g, ref_g[:rows])


@pytest.mark.parametrize("preset", ["osrl-paper", "osrl-ensemble", "osrl-projected"])
@pytest.mark.parametrize("attacker", ["fgsm-critic", "shield-aware"])
def test_batched_rows_equal_aec_rows_with_osrl_shields(preset, attacker):
    from osrl_arena.attacks import make_attacker
    from osrl_arena.shields.presets import make_shield

    victim = _victim()
    try:
        make_shield(preset, "ddpg-invertedpendulum")
    except Exception as err:  # pragma: no cover - the models ship with the repo
        pytest.skip(f"dynamics model missing: {err}")

    def agents():
        shield = make_shield(preset, "ddpg-invertedpendulum")
        kw = {"shield": shield} if attacker == "shield-aware" else {}
        return make_attacker(attacker, victim, **kw), shield

    kw = dict(KW, eps=1.5, attack_rate=0.5)
    alone = []
    for s in SEEDS:
        a, sh = agents()
        alone.append(play_episode(a, sh, victim, seed=s, **kw))
    a, sh = agents()
    batched = play_batch(a, sh, victim, SEEDS, **kw)
    for x, y in zip(alone, batched):
        assert (x.return_, x.length, x.attacked_steps, x.detections, x.detected_attacked) == (y.return_, y.length, y.attacked_steps, y.detections, y.detected_attacked)
