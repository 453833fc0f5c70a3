"""Potential-based shaping of the attacker's reward (osrl_arena.attacks.shaping): each step's shaped reward is the
plain one plus γ Φ(x') - Φ(x) with Φ = -Q_victim(x, π(x)) computed apart, 0 at a terminal state and the truncated
state's own at a truncation; the batched view shapes each row as the single view shapes its episode; evaluations
play the plain view; a victim without a critic is one clear error."""

from __future__ import annotations

import numpy as np
import pytest

from osrl_arena.attacks.shaping import ShapedBatchRole, ShapedRole, VictimValue
from osrl_arena.env.batch_role import BatchRoleEnv
from osrl_arena.env.role import RoleEnv
from osrl_arena.errors import ConfigError

VICTIM = "zhang2020-ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"
KW = dict(eps=0.3, eps_unit="scale", max_episode_steps=40)
GAMMA = 0.9


def _victim():
    from osrl_arena.victims import load_victim

    return load_victim(VICTIM)


def _kw(victim):
    return dict(KW, obs_scale=np.asarray(victim.card["obs_scale"], dtype=np.float64))


def _actions(seed: int, n: int, shape: tuple[int, ...]) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1.0, 1.0, shape) for _ in range(n)]


def test_each_shaped_reward_is_the_plain_one_plus_the_potential_difference():
    victim = _victim()
    phi = VictimValue(victim)
    plain = RoleEnv(TASK, "attacker", {"victim": victim}, **_kw(victim))
    shaped = ShapedRole(RoleEnv(TASK, "attacker", {"victim": _victim()}, **_kw(victim)), phi, GAMMA, 4)
    o1, _ = plain.reset(seed=5)
    o2, _ = shaped.reset(seed=5)
    prev, steps, ended = phi(o1[None, :4])[0], 0, None
    for a in _actions(0, 200, plain.action_space.shape):
        o1, r1, te1, tr1, _ = plain.step(a)
        o2, r2, te2, tr2, _ = shaped.step(a)
        assert np.array_equal(o1, o2) and (te1, tr1) == (te2, tr2)
        nxt = 0.0 if te1 else phi(o1[None, :4])[0]
        assert r2 == pytest.approx(r1 + GAMMA * nxt - prev, rel=1e-12, abs=1e-9)
        prev, steps = nxt, steps + 1
        if te1 or tr1:
            ended = "terminated" if te1 else "truncated"
            break
    assert ended is not None and steps > 1
    assert abs(r2 - r1) > 0  # the shaping does change the reward


def test_the_batched_view_shapes_every_row_through_its_restarts():
    victim = _victim()
    phi, rows = VictimValue(victim), 3
    plain = BatchRoleEnv(TASK, "attacker", {"victim": victim}, rows=rows, **_kw(victim))
    shaped = ShapedBatchRole(BatchRoleEnv(TASK, "attacker", {"victim": _victim()}, rows=rows, **_kw(victim)), phi,
                             GAMMA, 4)
    plain.seed(11)
    shaped.seed(11)
    o1, o2 = plain.reset(), shaped.reset()
    prev, kinds = phi(o1[:, :4]), set()
    for a in _actions(1, 100, (rows, 4)):
        o1, r1, d1, infos = plain.step(a)
        o2, r2, d2, _ = shaped.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(d1, d2)
        nxt = phi(o1[:, :4])
        for i in np.flatnonzero(d1):
            truncated = infos[i].get("TimeLimit.truncated", False)
            kinds.add("truncated" if truncated else "terminated")
            nxt[i] = phi(np.asarray(infos[i]["terminal_observation"])[None, :4])[0] if truncated else 0.0
        assert np.allclose(r2, r1.astype(np.float64) + GAMMA * nxt - prev, rtol=1e-6, atol=1e-4)
        prev = phi(o1[:, :4])  # a restarted row's potential is its new episode's start
    assert "truncated" in kinds  # 40-step episodes: rows restart within the 100 steps


def test_a_victim_without_a_critic_cannot_shape():
    from types import SimpleNamespace

    with pytest.raises(ConfigError, match="needs the victim's critic"):
        VictimValue(SimpleNamespace(name="no-critic", actor=_victim().actor, critic=None))


def test_training_shapes_and_evaluation_does_not(tmp_path):
    from osrl_arena.attacks.training import RoleTrainConfig, make_role_env, resolve_config

    _victim()
    cfg = resolve_config(RoleTrainConfig(victim=VICTIM, eps=0.3, eps_unit="scale", shaping="victim-q",
                                         max_episode_steps=40, gamma=GAMMA))
    assert isinstance(make_role_env(cfg, monitor=False).env, RoleEnv)  # ShapedRole around the view
    assert isinstance(make_role_env(cfg, monitor=False), ShapedRole)
    assert not isinstance(make_role_env(cfg, monitor=False, shaped=False), ShapedRole)
    with pytest.raises(ValueError, match="shield run takes none"):
        RoleTrainConfig(victim=VICTIM, role="shield", shaping="victim-q")
