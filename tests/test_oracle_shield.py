"""The oracle shields (issue 27's diagnostics): detection read off the arena's attacked flag, on every driver,
and kept out of every ranking."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from osrl_arena.agents import BaseAgent, NoAttack, RandomVictim
from osrl_arena.dynamics import collect, fit, split_episodes
from osrl_arena.env.batch import play_batch
from osrl_arena.env.play import play_episode
from osrl_arena.errors import ConfigError
from osrl_arena.leaderboard import build_leaderboard, leaderboard_text
from osrl_arena.leaderboard.metrics import is_diagnostic
from osrl_arena.shields.osrl import OSRLShield
from osrl_arena.shields.presets import PRESETS, ShieldPreset

TASK = "Hopper-v5"
EPS = 0.05


class Nudge(BaseAgent):
    """Pushes every feature by 1% of eps (far inside beta = eps/2) wherever the schedule allows."""

    role, name = "attacker", "nudge"

    def act(self, obs):
        spec = self._spec()
        return np.full((len(obs), spec.obs_dim), 0.01) * spec.attack_allowed(np.asarray(obs))[:, None]


@pytest.fixture(scope="module")
def models():
    data = collect(TASK, RandomVictim(), 4, seed=0, max_episode_steps=20)
    train, val = split_episodes(data, seed=0)[:2]
    return {"sim": fit("sim", train, val, task=TASK)[0], "linear": fit("linear", train, val)[0]}


def _shield(model, detection):
    return OSRLShield(model, "eps/2", beta_first="init-spread", detection=detection, task=TASK)


def test_the_oracle_fires_exactly_on_the_attacked_steps_where_the_rule_sees_nothing(models):
    kw = dict(task=TASK, eps=EPS, attack_rate=0.5, max_episode_steps=40, record_trajectory=True)
    rule = play_episode(Nudge(), _shield(models["sim"], "rule"), RandomVictim(), seed=1, **kw)
    # 1% of eps: far inside beta even for the exact model, which misses most of them.
    assert rule.attacked_steps > 5 and rule.detected_attacked < rule.attacked_steps / 2
    for kind in ("sim", "linear"):
        rec = play_episode(Nudge(), _shield(models[kind], "oracle"), RandomVictim(), seed=1, **kw)
        tr = rec.trajectory
        assert rec.attacked_steps > 5
        assert 0 < tr["attacked"].sum() < rec.length
        np.testing.assert_array_equal(tr["detected"], tr["attacked"])
        assert rec.detections == rec.detected_attacked == rec.attacked_steps
    # With the exact model too, the victim acts on the truth wherever the observation determines the state.
    tr = rec.trajectory if kind == "sim" else play_episode(
        Nudge(), _shield(models["sim"], "oracle"), RandomVictim(), seed=1, **kw).trajectory
    exact = tr["attacked"] & ~models["sim"].inexact(tr["true_obs"])
    assert exact.sum() > 3
    np.testing.assert_allclose(tr["shielded_obs"][exact], tr["true_obs"][exact], rtol=0, atol=1e-9)


def test_clean_episodes_never_fire_and_the_batch_engine_agrees_with_the_aec_env(models):
    kw = dict(task=TASK, eps=EPS, max_episode_steps=30)
    clean = play_episode(NoAttack(), _shield(models["linear"], "oracle"), RandomVictim(), seed=0, **kw)
    assert clean.length > 5 and clean.detections == 0
    seeds = [0, 5, 17, 18]
    alone = [play_episode(Nudge(), _shield(models["linear"], "oracle"), RandomVictim(), seed=s, attack_rate=0.5, **kw)
             for s in seeds]
    batch = play_batch(Nudge(), _shield(models["linear"], "oracle"), RandomVictim(), seeds, attack_rate=0.5, **kw)
    assert [(r.return_, r.detections, r.attacked_steps) for r in batch] == \
        [(r.return_, r.detections, r.attacked_steps) for r in alone]
    assert all(r.detections == r.attacked_steps > 0 for r in batch)


def test_an_attacker_trains_against_an_oracle_through_the_role_views(models):
    from osrl_arena.env.batch_role import BatchRoleEnv
    from osrl_arena.env.role import RoleEnv

    shield = _shield(models["linear"], "oracle")
    env = RoleEnv(TASK, "attacker", {"victim": RandomVictim(), "shield": shield}, eps=EPS, max_episode_steps=10)
    env.reset(seed=0)
    for _ in range(12):  # full-eps samples always change the observation: the oracle fires on every step
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert shield.detected.all()
        if term or trunc:
            env.reset()
    env.close()
    shield = _shield(models["linear"], "oracle")
    venv = BatchRoleEnv(TASK, "attacker", {"victim": RandomVictim(), "shield": shield}, rows=3, eps=EPS,
                        max_episode_steps=10)
    venv.reset()
    for _ in range(12):
        venv.step(np.stack([venv.action_space.sample() for _ in range(3)]))
        assert shield.detected.all()
    venv.close()


def test_without_the_flags_it_refuses_and_the_presets_keep_the_word(models):
    shield = _shield(models["linear"], "oracle")
    from osrl_arena.env import ArenaEnv

    arena = ArenaEnv(task=TASK, eps=EPS)
    shield.setup(arena.spec)
    arena.close()
    shield.reset([0])
    with pytest.raises(RuntimeError, match="needs the arena's attacked flags before each act"):
        shield.act(np.zeros((1, shield._spec().shield_obs_dim)))
    with pytest.raises(ConfigError, match="no beta to calibrate"):
        OSRLShield(models["linear"], "calibrated", detection="oracle")
    with pytest.raises(ConfigError, match="detection must be one of rule, oracle"):
        OSRLShield(models["linear"], detection="guess")
    with pytest.raises(ConfigError, match="go together"):
        ShieldPreset("osrl-peek", detection="oracle")
    with pytest.raises(ConfigError, match="go together"):
        ShieldPreset("osrl-oracle-like")
    assert {p.id for p in PRESETS.values() if p.diagnostic} == {p.id for p in PRESETS.values() if is_diagnostic(p.id)}
    assert {p.id for p in PRESETS.values() if p.diagnostic} == {"osrl-oracle-v1", "osrl-oracle-sim-v1"}


def test_the_leaderboard_shows_diagnostics_apart_and_never_ranks_them():
    rows = []
    # The oracle beats both defences against both attackers: ranked, it would be the best worst case.
    means = {("none", "passthrough"): 10, ("a", "passthrough"): 2, ("b", "passthrough"): 4,
             ("none", "osrl-paper-v2"): 9, ("a", "osrl-paper-v2"): 5, ("b", "osrl-paper-v2"): 3,
             ("none", "osrl-oracle-v1"): 10, ("a", "osrl-oracle-v1"): 9, ("b", "osrl-oracle-v1"): 9}
    for (att, sh), m in means.items():
        for e in range(4):
            rows.append(dict(task="T", victim="v", attacker=att, shield=sh, eps=1.0, attack_rate=0.0 if att == "none" else 1.0,
                             schedule="bernoulli", episode=e, seed=e, length=10, attacked_steps=0, detections=0,
                             **{"return": m + 0.1 * e}))
    board = build_leaderboard(pd.DataFrame(rows), reps=200, rng=0)
    (s,) = board.sections
    assert list(s.matrix.columns) == ["passthrough", "osrl-paper-v2"]
    assert list(s.diagnostics.columns) == ["osrl-oracle-v1"]
    assert list(s.worst.index)[0] == "osrl-paper-v2" and "osrl-oracle-v1" not in s.game.shield_mix.index
    assert "osrl-oracle-v1" not in set(board.ladder["player"])
    text = leaderboard_text(pd.DataFrame(rows), reps=200)
    assert "Diagnostics, not defences" in text
    assert is_diagnostic("ddpg+osrl-oracle-sim-v1") and is_diagnostic("mix(osrl-oracle-v1:0.5,passthrough:0.5)")
    assert not is_diagnostic("osrl-paper-v2") and not is_diagnostic("coracle-v1")
