"""Tests of the drift-aware attacker (osrl_arena.attacks.drift_aware) against the drift shields, with the shipped
InvertedPendulum victim and its dynamics model: no test of the shield fires where the attacker's box is
non-empty, the perturbation is nonzero and inside the eps-ball, batched == AEC rows, the registry's errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osrl_arena.errors import ConfigError

torch.set_num_threads(1)

VICTIM = "ddpg-invertedpendulum"
PRESETS = ["osrl-drift", "osrl-drift-paper", "osrl-drift-projected"]


def _shipped():
    from osrl_arena.shields.presets import make_shield
    from osrl_arena.victims import load_victim

    try:
        victim = load_victim(VICTIM)
        make_shield("osrl-drift", VICTIM)
    except Exception as err:  # pragma: no cover - the victim and its model ship with the repo
        pytest.skip(f"shipped victim or drift calibration missing: {err}")
    return victim


def _instrumented(attacker, shield, log):
    """Record per step (row 0): the attacker's perturbation, whether its box was empty, the shield's flags."""
    att_act, sh_act = attacker.act, shield.act

    def a_act(obs):
        out = att_act(obs)
        log.append({"a": out[0].copy(), "empty": bool(attacker.empty[0]), "S_prev": float(shield._S[0])})
        return out

    def s_act(obs):
        out = sh_act(obs)
        log[-1].update(fired=bool(shield.detected[0]), S=float(shield.cusum[0]), first=bool(obs[0, -1] == 1.0))
        return out

    attacker.act, shield.act = a_act, s_act


def _logged_episodes(preset: str, seeds, cusum: str = "budget", norm: str | None = None) -> list[dict]:
    """Drift-aware against ``preset`` (its norm replaced by ``norm``) on InvertedPendulum, one episode per seed,
    logged per step by :func:`_instrumented`."""
    from osrl_arena import play_episode
    from osrl_arena.attacks import make_attacker
    from osrl_arena.env import ArenaEnv
    from osrl_arena.shields.presets import make_shield

    victim = _shipped()
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=1.5, max_episode_steps=100)
    victim.setup(arena.spec)
    log: list[dict] = []
    for seed in seeds:
        shield = make_shield(preset, VICTIM)
        if norm is not None:
            shield.norm = norm
        attacker = make_attacker("drift-aware", victim, shield=shield, cusum=cusum)
        shield.setup(arena.spec)
        attacker.setup(arena.spec)
        _instrumented(attacker, shield, log)
        play_episode(attacker, shield, victim, seed=seed, env=arena)
    arena.close()
    return log


# The default suite keeps osrl-drift-projected with cusum="hold"; the other five run by name
# (pytest -m slow tests/test_drift_aware.py).
@pytest.mark.parametrize(
    "preset, cusum",
    [(p, c) if (p, c) == ("osrl-drift-projected", "hold") else pytest.param(p, c, marks=pytest.mark.slow)
     for p in PRESETS for c in ("budget", "hold")],
)
def test_no_test_fires_where_the_box_is_not_empty(preset, cusum):
    log = _logged_episodes(preset, range(4), cusum=cusum)
    feasible = [s for s in log if not s["empty"]]
    assert len(feasible) >= len(log) / 2
    assert not any(s["fired"] for s in feasible), [i for i, s in enumerate(log) if s["fired"] and not s["empty"]]
    a = np.array([s["a"] for s in log])
    assert np.abs(a).max() <= 1.0 and (np.abs(a).max(axis=1) > 0).mean() > 0.8  # in the eps-ball, nonzero
    # (zero on anchoring steps where the truth is in the box: every k-th step and the first)
    if cusum == "hold":  # s_t <= drift: the CUSUM never grows
        assert all(s["S"] <= s["S_prev"] + 1e-12 for s in feasible if not s["first"])


def test_alarm_rate_on_attacked_steps_is_near_zero_against_osrl_drift():
    from osrl_arena.attacks.registry import make_opponents
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.batch import play_batch

    victim = _shipped()
    arenas = [ArenaEnv(task="InvertedPendulum-v5", eps=1.5, max_episode_steps=100) for _ in range(5)]
    victim.setup(arenas[0].spec)
    rates = {}
    for name in ("shield-aware", "drift-aware"):
        # Five episodes in lockstep: the records of five played alone (test_batched_rows_equal_aec_rows).
        attacker, shield = make_opponents(name, "osrl-drift", victim, VICTIM, arenas[0].spec)
        recs = play_batch(attacker, shield, victim, list(range(5)), arenas=arenas)
        rates[name] = sum(r.detected_attacked for r in recs) / sum(r.attacked_steps for r in recs)
    for arena in arenas:
        arena.close()
    assert rates["drift-aware"] <= 0.05 and rates["shield-aware"] > 0.5, rates


@pytest.mark.parametrize(
    "preset", [pytest.param(p, marks=pytest.mark.slow) if p == "osrl-drift" else p for p in PRESETS]
)
def test_batched_rows_equal_aec_rows(preset, alone_and_batched):
    from osrl_arena.attacks import make_attacker
    from osrl_arena.shields.presets import make_shield

    victim = _shipped()
    seeds = [11, 3, 7, 25, 1]
    kw = dict(task="InvertedPendulum-v5", eps=1.5, attack_rate=0.5, max_episode_steps=60)

    def agents():
        shield = make_shield(preset, VICTIM)
        return make_attacker("drift-aware", victim, shield=shield), shield

    alone, batched = alone_and_batched(agents, victim, seeds, **kw)
    for x, y in zip(alone, batched):
        assert (x.return_, x.length, x.attacked_steps, x.detections, x.detected_attacked) == (
            y.return_, y.length, y.attacked_steps, y.detections, y.detected_attacked
        )
    assert sum(r.attacked_steps for r in batched) > 0


def test_against_a_plain_osrl_shield_it_is_shield_aware():
    from osrl_arena import play_episode
    from osrl_arena.attacks.registry import make_opponents
    from osrl_arena.env import ArenaEnv

    victim = _shipped()
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=1.5, max_episode_steps=60)
    victim.setup(arena.spec)
    recs = {}
    for name in ("shield-aware", "drift-aware"):
        attacker, shield = make_opponents(name, "osrl-calibrated", victim, VICTIM, arena.spec)
        recs[name] = play_episode(attacker, shield, victim, seed=2, env=arena)
    arena.close()
    assert recs["shield-aware"] == recs["drift-aware"]


def test_registry_needs_the_shield_and_checks_options():
    from osrl_arena.attacks import make_attacker
    from osrl_arena.attacks.registry import ATTACKER_NAMES

    assert "drift-aware" in ATTACKER_NAMES
    with pytest.raises(ConfigError, match="needs the shield it adapts to") as err:
        make_attacker("drift-aware", object())
    assert "\n" not in str(err.value) and "drift-aware" in str(err.value)
    victim = _shipped()
    from osrl_arena.shields.presets import make_shield

    with pytest.raises(ConfigError, match="cusum must be one of"):
        make_attacker("drift-aware", victim, shield=make_shield("osrl-drift", VICTIM), cusum="grow")


def test_zero_where_not_allowed_against_a_drift_shield():
    from osrl_arena.attacks import make_attacker
    from osrl_arena.env import ArenaEnv
    from osrl_arena.shields.presets import make_shield

    victim = _shipped()
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=1.5)
    spec = arena.spec
    victim.setup(spec)
    shield = make_shield("osrl-drift", VICTIM)
    attacker = make_attacker("drift-aware", victim, shield=shield)
    for agent in (shield, attacker):
        agent.setup(spec)
        agent.reset(list(range(16)))
    x = np.random.default_rng(0).normal(scale=0.05, size=(16, spec.obs_dim))
    allowed = np.arange(16) % 2 == 0
    for t in range(3):
        obs = np.column_stack([x, np.full(16, t / 1000), np.ones(16), allowed.astype(float)])
        a = attacker.act(obs)
        assert (a[~allowed] == 0).all() and np.abs(a).max() <= 1.0
        out = shield.act(np.column_stack([x + spec.eps * a, x, np.zeros((16, spec.act_dim)), np.full(16, float(t == 0))]))
        attacker.observe({"shielded_obs": out, "victim_action": np.zeros((16, spec.act_dim))})
    arena.close()


@pytest.mark.parametrize("norm", ["l2", "l2sq"])
def test_inside_every_ellipsoid_of_an_l2_drift_shield(norm):
    # An l2 / l2sq drift shield's tests are ellipsoids (1-step and CUSUM around x^, the anchor's around the
    # chain): wherever the truth passes them (the attacker's anchor), no test fires on what it sends, and it
    # does perturb (nonzero on most such steps, inside the eps-ball).
    # The card's thresholds, read as this norm's (l2sq: as squared distances).
    log = _logged_episodes("osrl-drift-projected", range(3), norm=norm)
    feasible = [s for s in log if not s["empty"]]
    assert len(feasible) >= len(log) / 2
    assert not any(s["fired"] for s in feasible), [i for i, s in enumerate(log) if s["fired"] and not s["empty"]]
    a = np.array([s["a"] for s in feasible])
    assert np.abs(a).max() <= 1.0 and (np.abs(a).max(axis=1) > 0).mean() > 0.5
