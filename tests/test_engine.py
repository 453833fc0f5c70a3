"""The batched lockstep engine gives exactly the records of episodes played one by one through the AEC env."""

from __future__ import annotations

import numpy as np
import pytest

from osrl_arena import ConstantVictim, NoAttack, Passthrough, RandomVictim, UniformNoise, play_episode
from osrl_arena.env.batch import play_batch
from osrl_arena.rows import BLOCK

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


def test_batch_of_more_than_one_block():
    seeds = list(range(BLOCK + 3))
    alone = [play_episode(UniformNoise(), Passthrough(), RandomVictim(), seed=s, **KW).return_ for s in seeds]
    batched = [r.return_ for r in play_batch(UniformNoise(), Passthrough(), RandomVictim(), seeds, **KW)]
    assert alone == batched


def test_same_seeds_same_records_and_order_does_not_matter():
    a = play_batch(UniformNoise(), Passthrough(), ConstantVictim(), [1, 2, 3], **KW)
    b = play_batch(UniformNoise(), Passthrough(), ConstantVictim(), [3, 1, 2], **KW)
    assert {r.seed: r.return_ for r in a} == {r.seed: r.return_ for r in b}


@pytest.mark.parametrize("preset", ["osrl-paper", "osrl-ensemble", "osrl-projected"])
@pytest.mark.parametrize("attacker", ["fgsm-critic", "shield-aware"])
def test_batched_rows_equal_aec_rows_with_osrl_shields(preset, attacker, alone_and_batched):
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
    alone, batched = alone_and_batched(agents, victim, SEEDS, **kw)
    for x, y in zip(alone, batched):
        assert (x.return_, x.length, x.attacked_steps, x.detections, x.detected_attacked) == (y.return_, y.length, y.attacked_steps, y.detections, y.detected_attacked)


# In a fresh process under another BLAS configuration (MKL's AVX2 kernels; by name, with two threads, and its
# SSE4.2 kernels: a minute each):
# (1) a row's network output and input gradient through osrl_arena.rows.blocked equal the row's alone, at its
# position of a 16-row block, whatever rows come with it; (2) episodes played alone and batched give the same
# records bit for bit. On this machine plain MKL SGEMM does not give a row the same bits across batch sizes on
# those paths (the "plain" count printed; benchmarks/blas_invariance.py), so neither rests on a BLAS property.
_CROSS_BLAS = r"""
import sys, numpy as np, torch
torch.set_num_threads(int(sys.argv[1]))
from osrl_arena import NoAttack, Passthrough, play_episode
from osrl_arena.attacks import make_attacker
from osrl_arena.env.batch import play_batch
from osrl_arena.rows import BLOCK, blocked
from osrl_arena.shields.presets import make_shield
from osrl_arena.victims import load_victim

def out_and_grad(fn, x):
    x = x.clone().requires_grad_(True)
    y = fn(x)
    return y.detach(), torch.autograd.grad(y.pow(2).sum(), x)[0]

rng = np.random.default_rng(0)
bad, plain = 0, 0
for name in ("zhang2020-ddpg-hopper", "zhang2020-ddpg-invertedpendulum"):
    v = load_victim(name)
    actor = v.actor
    for m in (17, 33, 50, 64):
        x = torch.as_tensor(rng.normal(size=(m, v.obs_dim)), dtype=torch.float32)
        ids = rng.integers(0, 3 * BLOCK, size=m)  # arbitrary positions, repeats included
        y, g = out_and_grad(lambda t: blocked(actor, t, row_ids=ids), x)
        y_plain = actor(x).detach()
        for k in range(m):
            block = torch.as_tensor(rng.normal(size=(BLOCK, x.shape[1])), dtype=torch.float32)  # any filler
            block[ids[k] % BLOCK] = x[k]
            yk, gk = out_and_grad(actor, block)
            bad += not (torch.equal(yk[ids[k] % BLOCK], y[k]) and torch.equal(gk[ids[k] % BLOCK], g[k]))
            block[k % BLOCK] = x[k]
            plain += not torch.equal(actor(block).detach()[k % BLOCK], y_plain[k])
print("rows: blocked", bad, "plain", plain)

name = "zhang2020-ddpg-invertedpendulum"
victim = load_victim(name)
def agents(attack, preset):
    shield = Passthrough() if preset is None else make_shield(preset, name)
    extra = {"shield": shield} if attack == "drift-aware" else {}
    return (NoAttack() if attack is None else make_attacker(attack, victim, **extra)), shield
key = lambda r: (r.return_, r.length, r.attacked_steps, r.detections, r.detected_attacked)
episodes = []
for attack, preset, seeds in ((None, None, range(40)), ("fgsm-critic", "osrl-paper", range(40)),
                              ("drift-aware", "osrl-drift", [*range(100, 110), 3, 19, 35, 51])):
    kw = dict(task=victim.task, eps=0.3, attack_rate=0.5, max_episode_steps=15)
    alone = [play_episode(*agents(attack, preset), victim, seed=s, **kw) for s in seeds]
    batched = play_batch(*agents(attack, preset), victim, list(seeds), **kw)
    episodes += [(attack, preset, a.seed) for a, b in zip(alone, batched) if key(a) != key(b)]
    assert attack is None or any(r.attacked_steps for r in alone)
print("episodes:", episodes)
print("ALL EQUAL" if bad == 0 and not episodes else "MISMATCH")
"""


@pytest.mark.parametrize(
    "isa, threads",
    [("AVX2", 1), pytest.param("AVX2", 2, marks=pytest.mark.slow), pytest.param("SSE4_2", 1, marks=pytest.mark.slow)],
)
def test_batched_rows_equal_aec_rows_under_other_blas_settings(isa, threads):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MKL_ENABLE_INSTRUCTIONS": isa, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    done = subprocess.run(
        [sys.executable, "-c", _CROSS_BLAS, str(threads)], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("ALL EQUAL"), done.stdout[-2000:]


def test_an_agent_returning_the_wrong_number_of_rows_is_named():
    from osrl_arena.errors import ArenaActionError

    class OneRow(UniformNoise):
        def act(self, obs):
            return super().act(obs)[:1]

    with pytest.raises(ArenaActionError, match=r"attacker agent 'uniform' returned actions of shape \(1, 4\) for a batch of 16 rows"):
        play_episode(OneRow(), Passthrough(), ConstantVictim(), seed=0, **KW)


def test_batched_trajectories_equal_aec_trajectories():
    from osrl_arena.attacks import make_attacker

    victim = _victim()
    kw = dict(KW, eps=1.5)
    alone = [play_episode(make_attacker("fgsm-critic", victim), Passthrough(), victim, seed=s, record_trajectory=True, **kw) for s in SEEDS]
    batched = play_batch(make_attacker("fgsm-critic", victim), Passthrough(), victim, SEEDS, record_trajectory=True, **kw)
    for a, b in zip(alone, batched):
        assert a.trajectory.keys() == b.trajectory.keys() and len(a.trajectory["reward"]) == a.length
        for k in a.trajectory:
            np.testing.assert_array_equal(a.trajectory[k], b.trajectory[k])
    assert play_batch(NoAttack(), Passthrough(), victim, SEEDS, **kw)[0].trajectory is None


def test_seed_overrides_replay_another_seeding_in_both_drivers():
    victim = _victim()
    overrides = [{"task": 100 + i, "victim": 7, "attacker": 9} for i in range(len(SEEDS))]
    batched = play_batch(UniformNoise(), Passthrough(), victim, SEEDS, seed_overrides=overrides, **KW)
    alone = [play_episode(UniformNoise(), Passthrough(), victim, seed=s, seed_overrides=o, **KW) for s, o in zip(SEEDS, overrides)]
    assert [(r.return_, r.length, r.attacked_steps) for r in alone] == [(r.return_, r.length, r.attacked_steps) for r in batched]
    default = play_batch(UniformNoise(), Passthrough(), victim, SEEDS, **KW)
    assert [r.return_ for r in default] != [r.return_ for r in batched]
    with pytest.raises(ValueError, match="unknown keys \\['tsak'\\]"):
        play_batch(NoAttack(), Passthrough(), victim, SEEDS[:1], seed_overrides=[{"tsak": 1}], **KW)
    with pytest.raises(ValueError, match="one seed_overrides entry per seed: got 1 for 5"):
        play_batch(NoAttack(), Passthrough(), victim, SEEDS, seed_overrides=[{}], **KW)


def test_natural_returns_are_the_plain_tasks_episodes():
    """The cards' clean returns, played in the arena, equal a plain Gymnasium loop over the same seeds."""
    import gymnasium as gym

    from osrl_arena.env.batch import natural_returns

    from osrl_arena.victims import load_victim

    victim = load_victim("ddpg-hopper")
    env = gym.make("Hopper-v5", max_episode_steps=100)
    expected = []
    for seed in (4, 5, 6):
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(victim.act(obs[None])[0])
            total, done = total + float(r), terminated or truncated
        expected.append(total)
    got = natural_returns(victim, "Hopper-v5", 3, seed=4, max_episode_steps=100)
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    assert len(set(np.round(got, 6))) == 3  # three different starts
