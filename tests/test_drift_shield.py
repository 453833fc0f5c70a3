"""Tests of the drift-resistant shield (osrl_arena.shields.drift): the CUSUM and the anchored k-step test on
hand-made cases, a slow-drift attack plain OSRL misses, bounds, config errors, and (with the shipped models)
batched == AEC rows, the clean false-alarm rate, and the shield-aware attacker against it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from osrl_arena.agents import ArenaSpec
from osrl_arena.dynamics import LinearDynamics
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.shields import OSRLShield
from osrl_arena.shields.drift import DriftShield, drift_calibration_key, rollout_sigma

torch.set_num_threads(1)

VICTIM = "ddpg-invertedpendulum"


def make_spec(n: int = 2, m: int = 2, eps: float = 100.0, low: float = -np.inf, high: float = np.inf) -> ArenaSpec:
    return ArenaSpec(task="toy", obs_dim=n, act_dim=m, eps=np.full(n, eps), low=np.full(n, low),
                     high=np.full(n, high), act_low=-np.ones(m), act_high=np.ones(m), max_episode_steps=100)


def linear_model(n: int = 2, m: int = 2, a: float = 1.0, b: float = 0.0) -> LinearDynamics:
    model = LinearDynamics(n, m)
    with torch.no_grad():
        model.A.copy_(torch.eye(n) * a)
        model.B.copy_(torch.eye(n, m) * b)
    return model


def drift_shield(model=None, rows: int = 1, spec: ArenaSpec | None = None, **kw) -> DriftShield:
    kw = {"beta": 1.0, "k": 5, "sigma": np.ones((10, 2)), "anchor_c": np.inf, "drift": 0.5, "h": 2.0, **kw}
    beta = kw.pop("beta")
    shield = DriftShield(model or linear_model(), beta, **kw)
    shield.setup(spec or make_spec())
    shield.reset(list(range(rows)))
    return shield


def shield_obs(x_tilde, last_out, last_act, first=0.0) -> np.ndarray:
    x_tilde, last_out, last_act = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (x_tilde, last_out, last_act))
    return np.hstack([x_tilde, last_out, last_act, np.full((x_tilde.shape[0], 1), float(first))])


def play(shield, x_tildes, act=np.zeros(2)):
    """Feed a sequence of x~ (true state 0 throughout); return outputs and per-step flags."""
    out, outs, flags = np.zeros(2), [], []
    for t, xt in enumerate(x_tildes):
        out = shield.act(shield_obs(xt, out, act, first=float(t == 0)))[0]
        outs.append(out)
        flags.append((bool(shield.detected[0]), bool(shield.fired_step[0]), bool(shield.fired_cusum[0]),
                      bool(shield.fired_anchor[0]), float(shield.cusum[0])))
    return np.array(outs), flags


# --- hand-made cases ---------------------------------------------------------------------------------------


def test_cusum_accumulates_scores_above_drift_and_fires_above_h():
    shield = drift_shield(drift=0.5, h=1.0)
    s = [0.0, 0.9, 0.9, 0.9, 0.2, 0.2, 0.2, 0.2]
    # An identity model, x~_t = last output + s_t (linf, beta 1): the 1-step score is s_t (float32 model).
    out, S, fired = np.zeros(2), [], []
    for t, st_ in enumerate(s):
        xt = out + st_
        out = shield.act(shield_obs(xt, out, np.zeros(2), first=float(t == 0)))[0]
        S.append(float(shield.cusum[0]))
        fired.append(bool(shield.fired_cusum[0]))
    np.testing.assert_allclose(S, [0.0, 0.4, 0.8, 1.2, 0.9, 0.6, 0.3, 0.0], atol=1e-6)
    assert fired == [False, False, False, True, False, False, False, False]


def test_anchor_reanchors_every_k_clean_steps():
    shield = drift_shield(k=3, sigma=np.ones((6, 2)), anchor_c=2.0)
    ages = []
    out = np.zeros(2)
    for t in range(8):
        out = shield.act(shield_obs(np.zeros(2), out, np.zeros(2), first=float(t == 0)))[0]
        ages.append(int(shield.age[0]))
    assert ages == [0, 1, 2, 3, 1, 2, 3, 1]
    assert not shield.detected.any()


def slow_walk(beta: float, steps: int, frac: float = 0.9) -> list[np.ndarray]:
    """x~_t = truth (0) + p_t, p_t = frac * beta * t: each step moves frac * beta from the last one."""
    return [np.full(2, frac * beta * t) for t in range(steps)]


def test_slow_drift_is_caught_by_cusum_and_anchor_but_not_by_plain_osrl():
    walk = slow_walk(1.0, 30)
    # Plain OSRL (exact model x_t = x_{t-1}): the walk stays 0.9 beta from its last output, never fires.
    osrl = OSRLShield(linear_model(), beta=1.0)
    osrl.setup(make_spec())
    osrl.reset([0])
    out = np.zeros(2)
    for t, xt in enumerate(walk):
        out = osrl.act(shield_obs(xt, out, np.zeros(2), first=float(t == 0)))[0]
        assert not osrl.detected[0]
    np.testing.assert_allclose(out, walk[-1])  # the victim sees the whole walk: 26 beta off the truth
    # CUSUM alone: adds 0.4 a step, fires once S > h (step 6) and then holds (S capped, the walk goes on).
    # The victim then sees the chain from the anchor trusted at step 5 (k = 5) until the chain's max_age
    # (10 steps) makes it re-anchor on x~ anyway (x~ is within eps of the truth: eps is 100 here).
    outs, flags = play(drift_shield(drift=0.5, h=2.2), walk)
    fired = [f[2] for f in flags]
    assert not any(f[1] for f in flags[:6])  # the 1-step test does not fire before the CUSUM
    assert fired.index(True) == 6 and all(fired[6:])
    np.testing.assert_allclose(outs[6:15], 4.5)
    # Anchor alone (threshold 2 sigma = 2): the walk is 2.7 from the anchor (step 0) at step 3.
    outs, flags = play(drift_shield(h=np.inf, anchor_c=2.0, sigma=np.ones((10, 2))), walk)
    anchor = [f[3] for f in flags]
    assert anchor.index(True) == 3 and sum(anchor) >= 20
    np.testing.assert_allclose(outs[3:11], 0.0)  # the truth, while OSRL's victim sees 2.7 .. 9


def test_cusum_forgets_once_the_attack_stops():
    walk = slow_walk(1.0, 20) + [np.zeros(2)] * 20  # the truth again from step 20
    outs, flags = play(drift_shield(drift=0.5, h=2.0, anchor_c=3.0), walk)
    assert any(f[0] for f in flags[:20])
    assert not any(f[0] for f in flags[30:])  # S fell back below h; the anchor re-synchronised
    np.testing.assert_array_equal(outs[30:], 0.0)


def test_any_alarm_outputs_the_anchored_chain():
    shield = drift_shield(h=np.inf, anchor_c=np.inf)
    shield.act(shield_obs([[0.5, 0.0]], [[0.0, 0.0]], [[0.0, 0.0]], first=1.0))  # trusted: the anchor
    out = shield.act(shield_obs([[5.0, 0.0]], [[2.0, 0.0]], [[0.0, 0.0]]))  # x^ = 2, |5 - 2| > 1
    assert shield.fired_step[0] and not shield.fired_cusum[0] and not shield.fired_anchor[0]
    np.testing.assert_allclose(out, [[0.5, 0.0]])  # the chain from the anchor, not x^ from the last output


def test_projected_replacement_stays_in_the_eps_box_around_x_tilde():
    shield = drift_shield(h=np.inf, anchor_c=np.inf, replace="projected", spec=make_spec(eps=1.0))
    shield.act(shield_obs([[0.5, 0.0]], [[0.0, 0.0]], [[0.0, 0.0]], first=1.0))
    out = shield.act(shield_obs([[5.0, 0.0]], [[2.0, 0.0]], [[0.0, 0.0]]))
    assert shield.detected[0]
    np.testing.assert_allclose(out, [[4.0, 0.0]])  # the chain (0.5, 0) projected onto [x~ - 1, x~ + 1]


def test_rows_are_independent_and_memory_needs_reset():
    walk = slow_walk(1.0, 12)
    single, _ = play(drift_shield(), walk)
    shield = drift_shield(rows=3)
    out = np.zeros((3, 2))
    for t, xt in enumerate(walk):
        rows = np.stack([xt, np.zeros(2), -xt])
        out = shield.act(shield_obs(rows, out, np.zeros((3, 2)), first=float(t == 0)))
    np.testing.assert_array_equal(out[0], single[-1])
    with pytest.raises(RuntimeError, match="reset for 3 rows but got a batch of 1"):
        shield.act(shield_obs(np.zeros(2), np.zeros(2), np.zeros(2)))


def test_rollout_sigma_of_an_exact_model_is_zero_and_of_a_biased_one_grows():
    X = np.zeros((2, 6, 2))
    trace = [(X[:, t], np.zeros((2, 2)), np.full(2, t == 0), np.zeros(2)) for t in range(6)]
    valid = np.ones((2, 6), dtype=bool)
    np.testing.assert_array_equal(rollout_sigma(linear_model(), trace, valid, 3), 0.0)
    biased = linear_model()
    with torch.no_grad():
        biased.c.fill_(0.1)
    np.testing.assert_allclose(rollout_sigma(biased, trace, valid, 3), [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]], rtol=1e-6)


# --- the output never leaves the observation space ------------------------------------------------------

finite_or_wild = st.one_of(
    st.floats(-10, 10), st.sampled_from([1e30, -1e30, 1e300, -1e300, np.inf, -np.inf, np.nan]),
)


@settings(max_examples=100, deadline=None)
@given(
    steps=st.lists(st.lists(finite_or_wild, min_size=7, max_size=7), min_size=1, max_size=6),
    low=st.floats(-5, 0), width=st.floats(0, 10), infinite=st.booleans(), norm=st.sampled_from(["linf", "l2"]),
    coef=st.floats(-1e3, 1e3), anchor_c=st.sampled_from([0.5, np.inf]), replace=st.sampled_from(["prediction", "projected"]),
)
def test_output_always_finite_and_inside_bounds(steps, low, width, infinite, norm, coef, anchor_c, replace):
    spec = make_spec(low=-np.inf if infinite else low, high=np.inf if infinite else low + width)
    shield = drift_shield(linear_model(a=coef, b=coef), rows=1, spec=spec, norm=norm, anchor_c=anchor_c, h=0.5,
                          replace=replace)
    for t, row in enumerate(steps):
        obs = np.array([row])
        obs[:, -1] = 1.0 if t == 0 else 0.0
        out = shield.act(obs)
        assert out.shape == (1, 2)
        assert np.all(np.isfinite(out)), out
        assert np.all(out >= spec.low) and np.all(out <= spec.high), (out, spec.low, spec.high)


# --- config errors: one line each -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"k": 0}, "k must be an integer >= 1"),
        ({"k": 2.5}, "k must be an integer >= 1"),
        ({"k": 11}, r"sigma must have shape \(K >= k = 11, N = 2\)"),
        ({"sigma": np.ones((10, 3))}, "sigma must have shape"),
        ({"sigma": -np.ones((10, 2))}, "sigma must be finite and >= 0"),
        ({"sigma": "wide"}, "sigma must be a"),
        ({"anchor_c": 0.0}, "anchor_c must be a number > 0"),
        ({"h": -1.0}, "h must be a number > 0"),
        ({"h": "high"}, "h must be a number > 0"),
        ({"drift": -0.1}, "drift must be a finite number >= 0"),
        ({"drift": np.nan}, "drift must be a finite number >= 0"),
        ({"cap": np.inf}, "cap must be a finite number > 0"),
        ({"s_max": 1.0}, "s_max must be >= h"),
        ({"max_age": 3}, r"max_age must be in \[k = 5, K = 10\]"),
        ({"beta_c": [1.0, 0.0]}, "beta_c must be a number or"),
        ({"beta": "calibrated"}, "beta='calibrated' is not supported"),
        ({"norm": "l1"}, "norm must be one of linf, l2"),
        ({"replace": "blend"}, "replace must be one of prediction, projected"),
    ],
)
def test_bad_config_raises_config_error_with_one_line(kw, match):
    with pytest.raises(ConfigError, match=match) as err:
        drift_shield(**kw)
    assert "\n" not in str(err.value)


# --- with the shipped victim and its dynamics model --------------------------------------------------------


def _shipped(preset: str = "osrl-drift"):
    from osrl_arena.shields.presets import make_shield
    from osrl_arena.victims import load_victim

    try:
        victim = load_victim(VICTIM)
        make_shield(preset, VICTIM)
    except Exception as err:  # pragma: no cover - the victim and its model ship with the repo
        pytest.skip(f"shipped victim or drift calibration missing: {err}")
    return victim


@pytest.mark.parametrize("preset", ["osrl-drift", "osrl-drift-projected"])
@pytest.mark.parametrize("attacker", ["fgsm-critic", "shield-aware"])
def test_batched_rows_equal_aec_rows(attacker, preset, alone_and_batched):
    from osrl_arena.attacks import make_attacker
    from osrl_arena.shields.presets import make_shield

    victim = _shipped()
    seeds = [11, 3, 7, 25, 1]
    kw = dict(task="InvertedPendulum-v5", eps=1.5, attack_rate=0.5, max_episode_steps=150)

    def agents():
        shield = make_shield(preset, VICTIM)
        return make_attacker(attacker, victim, **({"shield": shield} if attacker == "shield-aware" else {})), shield

    alone, batched = alone_and_batched(agents, victim, seeds, **kw)
    for x, y in zip(alone, batched):
        assert (x.return_, x.length, x.attacked_steps, x.detections, x.detected_attacked) == (
            y.return_, y.length, y.attacked_steps, y.detections, y.detected_attacked
        )
    assert sum(r.detections for r in batched) > 0


def test_clean_false_alarm_rate_within_three_times_the_target():
    from osrl_arena.shields import run_episodes
    from osrl_arena.shields.loop import make_arenas
    from osrl_arena.shields.presets import get_preset, make_shield

    victim = _shipped()
    shield = make_shield("osrl-drift", VICTIM)
    flags = []
    orig = shield.act

    seeds = list(range(5000, 5005))  # not the calibration's episodes

    def act(obs):
        out = orig(obs)
        flags.append((shield.fired_cusum | shield.fired_anchor)[: len(seeds)])  # episode e is batch row e
        return out

    shield.act = act
    res = run_episodes(make_arenas("InvertedPendulum-v5", len(seeds)), shield, victim, seeds)
    drift_alarms = np.stack(flags, axis=1) & res.valid[:, : len(flags)]
    target = get_preset("osrl-drift").target_fpr
    assert drift_alarms.sum() / res.valid.sum() <= 3 * target
    assert res.firing_rate <= 3 * 2 * target  # the 1-step test's own (about target) on top


def test_shield_aware_never_trips_osrl_but_is_caught_by_the_drift_tests():
    from osrl_arena import play_episode
    from osrl_arena.attacks.registry import make_opponents
    from osrl_arena.env import ArenaEnv

    victim = _shipped()
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=1.5, max_episode_steps=100)
    victim.setup(arena.spec)
    detected = {}
    for preset in ("osrl-calibrated", "osrl-drift"):
        attacker, shield = make_opponents("shield-aware", preset, victim, VICTIM, arena.spec)
        rec = play_episode(attacker, shield, victim, seed=4, env=arena)
        detected[preset] = rec.detected_attacked / rec.attacked_steps
    arena.close()
    assert detected["osrl-calibrated"] == 0.0
    assert detected["osrl-drift"] > 0.5, detected


def test_make_shield_names_the_missing_drift_calibration(tmp_path, monkeypatch):
    import json
    import shutil

    from osrl_arena.shields.presets import make_shield
    from osrl_arena.victims import policies_dir

    src = policies_dir() / f"dyn-{VICTIM}-mlp"
    if not src.with_suffix(".json").exists():  # pragma: no cover
        pytest.skip("shipped dynamics model missing")
    card = json.loads(src.with_suffix(".json").read_text())
    card["calibration"] = {k: v for k, v in card["calibration"].items() if not k.startswith("drift:")}
    card["weights_file"] = "dyn-v0-mlp.pt"
    (tmp_path / "dyn-v0-mlp.json").write_text(json.dumps(card))
    shutil.copy(src.with_suffix(".pt"), tmp_path / "dyn-v0-mlp.pt")
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    key = drift_calibration_key("linf", "mean", 10, 0.01)
    with pytest.raises(ArtifactError, match="scripts/calibrate_drift.py --victim v0") as err:
        make_shield("osrl-drift", "v0")
    assert key in str(err.value)
    assert isinstance(make_shield("osrl-paper", "v0"), OSRLShield)


def test_drift_presets_build_from_the_card():
    from osrl_arena.shields.presets import get_preset, make_shield

    _shipped()
    shields = {p: make_shield(p, VICTIM) for p in ("osrl-drift", "osrl-drift-paper", "osrl-drift-projected")}
    for preset, shield in shields.items():
        assert isinstance(shield, DriftShield) and shield.name == get_preset(preset).id and shield.k == 10
    assert shields["osrl-drift-projected"].replace == "projected" and shields["osrl-drift"].replace == "prediction"
    assert shields["osrl-drift-paper"].beta_rule == "eps/2"
    np.testing.assert_array_equal(shields["osrl-drift"].beta_rule, shields["osrl-drift-paper"].beta_c_rule)
    with pytest.raises(ConfigError, match="gate must be None"):
        type(get_preset("osrl-drift"))("x-drift", defence="drift", model="ensemble", gate="auto")
