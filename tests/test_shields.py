"""Tests of osrl_arena.shields: the OSRL detector/replacer, the closed loop, calibration, presets."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from osrl_arena.agents import ArenaSpec, ConstantVictim, NoAttack, Passthrough, UniformNoise
from osrl_arena.dynamics import (
    EnsembleDynamics,
    FitConfig,
    LinearDynamics,
    fit,
    paper_dataset,
    save_dynamics,
    split_episodes,
    update_card,
)
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.shields import (
    PRESETS,
    OSRLShield,
    calibrate_beta,
    calibration_key,
    get_preset,
    make_shield,
    run_episodes,
)
from osrl_arena.shields.loop import make_arenas

torch.set_num_threads(1)

TASK = "InvertedPendulum-v5"


def make_spec(n: int = 2, m: int = 2, eps: float = 1.0, low: float = -np.inf, high: float = np.inf) -> ArenaSpec:
    return ArenaSpec(task="toy", obs_dim=n, act_dim=m, eps=np.full(n, eps), low=np.full(n, low),
                     high=np.full(n, high), act_low=-np.ones(m), act_high=np.ones(m), max_episode_steps=100)


def linear_model(n: int = 2, m: int = 2, a: float = 1.0, b: float = 0.0) -> LinearDynamics:
    """x^ = a * x + b * act (act padded/cut to n)."""
    model = LinearDynamics(n, m)
    with torch.no_grad():
        model.A.copy_(torch.eye(n) * a)
        model.B.copy_(torch.eye(n, m) * b)
    return model


def shield_obs(x_tilde, last_out, last_act, first=0.0) -> np.ndarray:
    x_tilde, last_out, last_act = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (x_tilde, last_out, last_act))
    return np.hstack([x_tilde, last_out, last_act, np.full((x_tilde.shape[0], 1), float(first))])


def ready(shield: OSRLShield, spec: ArenaSpec | None = None, rows: int = 1) -> OSRLShield:
    shield.setup(spec or make_spec())
    shield.reset(list(range(rows)))
    return shield


# --- detection and replacement on hand-made cases ------------------------------------------------------


def test_fires_iff_distance_exceeds_beta_linf():
    shield = ready(OSRLShield(linear_model(), beta=0.5), rows=4)  # x^ = last output
    last = np.zeros((4, 2))
    x_tilde = np.array([[0.4, -0.4], [0.5, 0.0], [0.6, 0.0], [0.0, -0.51]])
    out = shield.act(shield_obs(x_tilde, last, np.zeros((4, 2))))
    np.testing.assert_array_equal(shield.detected, [False, False, True, True])  # strictly greater than beta
    np.testing.assert_array_equal(out[:2], x_tilde[:2])  # passed through
    np.testing.assert_array_equal(out[2:], 0.0)  # replaced by the prediction
    np.testing.assert_allclose(shield.score, [0.8, 1.0, 1.2, 1.02])


def test_l2_norm_and_per_feature_beta():
    obs = shield_obs([[0.4, 0.4]], [[0.0, 0.0]], [[0.0, 0.0]])
    l2 = ready(OSRLShield(linear_model(), beta=0.5, norm="l2"))
    l2.act(obs)
    linf = ready(OSRLShield(linear_model(), beta=0.5, norm="linf"))
    linf.act(obs)
    assert l2.detected[0] and not linf.detected[0]  # ||(0.4, 0.4)||_2 = 0.57 > 0.5 >= 0.4
    per_feature = ready(OSRLShield(linear_model(), beta=np.array([1.0, 0.3])))
    per_feature.act(obs)
    assert per_feature.detected[0]  # 0.4 > 0.3 in feature 1


def test_l2sq_compares_the_squared_distance_with_beta():
    # Sec. 3.2's squared L2 against beta: ||(0.4, 0.4)||^2 = 0.32. Against beta = 0.3 it fires, against 0.33
    # not; the l2 shield with the same beta compares ||d|| = 0.566 and fires at both.
    obs = shield_obs([[0.4, 0.4]], [[0.0, 0.0]], [[0.0, 0.0]])
    for beta, fires in ((0.3, True), (0.33, False)):
        l2sq = ready(OSRLShield(linear_model(), beta=beta, norm="l2sq"))
        l2sq.act(obs)
        assert l2sq.detected[0] == fires
        np.testing.assert_allclose(l2sq.score, [0.32 / beta])
        l2 = ready(OSRLShield(linear_model(), beta=beta, norm="l2"))
        l2.act(obs)
        assert l2.detected[0]
    # Per-feature beta bounds each feature's squared share: 0.16 / 0.5 + 0.16 / 0.2 = 1.12 > 1.
    per_feature = ready(OSRLShield(linear_model(), beta=np.array([0.5, 0.2]), norm="l2sq"))
    per_feature.act(obs)
    np.testing.assert_allclose(per_feature.score, [1.12])


def test_l2sq_eps_half_is_the_scaled_squared_residual_against_eps_half():
    # The issue-27 reading: d = sum_i ((x~_i - x^_i) / scale_i)^2 over features of nonzero scale, against
    # beta = eps/2 with eps in scale units. Here eps = 0.5 scale units: beta 0.25.
    unit = np.array([2.0, 0.5, 0.0])
    spec = ArenaSpec(task="toy", obs_dim=3, act_dim=2, eps=0.5 * unit, low=np.full(3, -np.inf),
                     high=np.full(3, np.inf), act_low=-np.ones(2), act_high=np.ones(2), max_episode_steps=100,
                     eps_unit="scale", unit=unit)
    shield = ready(OSRLShield(linear_model(n=3), norm="l2sq"), spec, rows=3)
    d = np.array([[0.6, 0.2, 0.0], [0.6, 0.2, 5.0], [0.8, 0.0, 0.0]])  # (0.3)^2 + (0.4)^2 = 0.25: not above
    shield.act(shield_obs(d, np.zeros((3, 3)), np.zeros((3, 2))))
    expected = ((d[:, :2] / unit[:2]) ** 2).sum(axis=1) / 0.25
    np.testing.assert_allclose(shield.score, expected)  # the zero-scale feature is never compared
    np.testing.assert_array_equal(shield.detected, [False, False, False])
    shield.act(shield_obs(d * 1.01, np.zeros((3, 3)), np.zeros((3, 2))))
    np.testing.assert_array_equal(shield.detected, [True, True, False])


def test_l2sq_eps_half_refuses_an_eps_that_differs_per_feature():
    spec = ArenaSpec(task="toy", obs_dim=2, act_dim=2, eps=np.array([0.1, 0.2]), low=np.full(2, -np.inf),
                     high=np.full(2, np.inf), act_low=-np.ones(2), act_high=np.ones(2), max_episode_steps=100)
    with pytest.raises(ConfigError, match="one eps for all features"):
        ready(OSRLShield(linear_model(), norm="l2sq"), spec)
    with pytest.raises(ConfigError, match="norm must be one of linf, l2, l2sq"):
        OSRLShield(linear_model(), norm="l1")


def test_beta_eps_half_follows_the_spec():
    shield = ready(OSRLShield(linear_model()), make_spec(eps=3.0))
    np.testing.assert_array_equal(shield.beta, [1.5, 1.5])
    shield.setup(make_spec(eps=0.2))  # a new eps, a new beta
    np.testing.assert_array_equal(shield.beta, [0.1, 0.1])


def test_rolls_forward_under_sustained_attack_and_resyncs():
    # Exact model x_t = x_{t-1} + a_{t-1}; the attacker adds +2 (> beta = 0.5) for steps 3..7.
    shield = ready(OSRLShield(linear_model(b=1.0), beta=0.5))
    x, out, act = np.array([0.0, 0.0]), np.array([0.0, 0.0]), np.array([0.1, -0.2])
    for t in range(12):
        if t > 0:
            x = x + act
        attacked = 3 <= t < 8
        x_tilde = x + (2.0 if attacked else 0.0)
        out = shield.act(shield_obs(x_tilde, out, act, first=float(t == 0)))[0]
        if attacked:
            # Replaced every attacked step, by a prediction rolled from its own previous output.
            assert shield.detected[0]
        else:
            assert not shield.detected[0]
            np.testing.assert_array_equal(out, x_tilde)  # re-synchronised: trusts x~ again
        np.testing.assert_allclose(out, x, atol=1e-5)  # an exact model never loses the truth


def test_imperfect_model_drifts_and_resyncs_once_within_beta():
    # The model overshoots by 0.1 a step (truth: x = 0 throughout; x~ = 5 on steps 1..3). Under attack the
    # shield rolls forward from its own output, so its error compounds: 0.1, 0.2, 0.3, then 0.4 at step 4.
    model = linear_model(b=1.0)
    with torch.no_grad():
        model.c.fill_(0.1)

    def fired(beta: float) -> list[bool]:
        shield = ready(OSRLShield(model, beta=beta))
        out, act, flags = np.zeros(2), np.zeros(2), []
        for t in range(8):
            x_tilde = np.full(2, 5.0) if 1 <= t < 4 else np.zeros(2)
            out = shield.act(shield_obs(x_tilde, out, act, first=float(t == 0)))[0]
            flags.append(bool(shield.detected[0]))
        return flags

    # beta 0.45 > drift 0.4: back in sync at step 4, then clean again (0.1 < beta).
    assert fired(0.45) == [False, True, True, True, False, False, False, False]
    # beta 0.35 < drift 0.4: never re-syncs, the false alarms cascade (why calibration is closed-loop).
    assert fired(0.35) == [False] + [True] * 7


def test_first_step_mean_or_passthrough():
    model = linear_model()
    model.set_statistics(init_obs_mean=torch.tensor([1.0, 1.0]))
    obs = shield_obs([[1.2, 1.0], [3.0, 1.0]], np.zeros((2, 2)), np.zeros((2, 2)), first=1.0)
    mean = ready(OSRLShield(model, beta=0.5), rows=2)
    out = mean.act(obs)
    np.testing.assert_array_equal(mean.detected, [False, True])
    np.testing.assert_array_equal(out, [[1.2, 1.0], [1.0, 1.0]])
    passthrough = ready(OSRLShield(model, beta=0.5, first_step="passthrough"), rows=2)
    np.testing.assert_array_equal(passthrough.act(obs), obs[:, :2])
    assert not passthrough.detected.any()
    first_beta = ready(OSRLShield(model, beta=0.5, beta_first=5.0), rows=2)
    first_beta.act(obs)
    assert not first_beta.detected.any()


def test_projected_replacement_stays_within_eps_of_x_tilde():
    shield = ready(OSRLShield(linear_model(), beta=0.5, replace="projected"), make_spec(eps=1.0))
    out = shield.act(shield_obs([[3.0, 0.2]], [[0.0, 0.0]], [[0.0, 0.0]]))
    assert shield.detected[0]
    np.testing.assert_allclose(out, [[2.0, 0.0]])  # x^ = 0 projected onto [x~ - 1, x~ + 1]


def test_ensemble_gate_blends_where_members_disagree():
    model = EnsembleDynamics(2, 2, hidden=(4,), members=2)
    with torch.no_grad():
        for w in model.weights:
            w.zero_()
        for b in model.biases:
            b.zero_()
        model.biases[-1][0].fill_(1.0)  # member 0 predicts x + 1, member 1 predicts x - 1: mean x, spread 1
        model.biases[-1][1].fill_(-1.0)
    obs = shield_obs([[4.0, 4.0]], [[0.0, 0.0]], [[0.0, 0.0]])
    gated = ready(OSRLShield(model, beta=0.5, gate=0.25))
    np.testing.assert_allclose(gated.act(obs), [[3.0, 3.0]])  # w = 0.25: 0.25 * 0 + 0.75 * 4
    assert gated.detected[0]
    confident = ready(OSRLShield(model, beta=0.5, gate=2.0))
    np.testing.assert_allclose(confident.act(obs), [[0.0, 0.0]])
    with pytest.raises(ConfigError, match="gate needs a model with disagreement"):
        OSRLShield(linear_model(), gate=0.5)


def test_setup_refuses_other_tasks_and_sizes_and_bad_config():
    with pytest.raises(ArtifactError, match="trained on Hopper-v5"):
        OSRLShield(linear_model(), task="Hopper-v5").setup(make_spec())
    with pytest.raises(ArtifactError, match="model sizes"):
        OSRLShield(linear_model(3, 2)).setup(make_spec())
    with pytest.raises(ConfigError, match="norm must be one of linf, l2"):
        OSRLShield(linear_model(), norm="l1")
    with pytest.raises(ConfigError, match="calibration_victim"):
        OSRLShield(linear_model(), beta="calibrated").setup(make_spec())
    with pytest.raises(ValueError, match=r"expects shield observations \(n, 7\)"):
        ready(OSRLShield(linear_model())).act(np.zeros((1, 4)))


# --- the output never leaves the observation space --------------------------------------------------------

finite_or_wild = st.one_of(
    st.floats(-10, 10), st.sampled_from([1e30, -1e30, 1e300, -1e300, np.inf, -np.inf, np.nan]),
)


@settings(max_examples=150, deadline=None)
@given(
    rows=st.lists(st.lists(finite_or_wild, min_size=7, max_size=7), min_size=1, max_size=6),
    low=st.floats(-5, 0), width=st.floats(0, 10), infinite=st.booleans(),
    norm=st.sampled_from(["linf", "l2", "l2sq"]), replace=st.sampled_from(["prediction", "projected"]),
    first_step=st.sampled_from(["mean", "passthrough"]), coef=st.floats(-1e3, 1e3),
)
def test_output_always_inside_bounds(rows, low, width, infinite, norm, replace, first_step, coef):
    spec = make_spec(low=-np.inf if infinite else low, high=np.inf if infinite else low + width)
    obs = np.array(rows)
    obs[:, -1] = np.where(np.nan_to_num(obs[:, -1]) > 0, 1.0, 0.0)
    shield = ready(OSRLShield(linear_model(a=coef, b=coef), beta=0.5, norm=norm, replace=replace,
                              first_step=first_step), spec, rows=len(obs))
    out = shield.act(obs)
    assert out.shape == (len(obs), 2)
    assert np.all(np.isfinite(out)), out
    assert np.all(out >= spec.low) and np.all(out <= spec.high), (out, spec.low, spec.high)
    assert shield.detected.shape == (len(obs),)


# --- the closed loop and calibration --------------------------------------------------------------------


@pytest.fixture(scope="module")
def pendulum_models():
    data = paper_dataset(TASK, ConstantVictim(), episodes=30, seed=0)
    train, val, _ = split_episodes(data, seed=0)
    cfg = FitConfig(hidden=(32, 32), max_epochs=20, members=2, horizon=4, multistep_epochs=3)
    return {kind: fit(kind, train, val, seed=0, config=cfg, task=TASK)[0] for kind in ("linear", "mlp", "ensemble", "multistep", "sim")}


def test_closed_loop_counts_attacks_and_detections(pendulum_models):
    seeds = [1, 2, 3]
    clean = run_episodes(make_arenas(TASK, 3), Passthrough(), ConstantVictim(), seeds, attacker=NoAttack())
    assert not clean.fired.any() and not clean.attacked.any()
    assert clean.valid.sum() == clean.lengths.sum() and np.all(clean.returns <= clean.lengths)
    shield = OSRLShield(pendulum_models["linear"], "eps/2", task=TASK)
    attacked = run_episodes(make_arenas(TASK, 3, eps=1.5), shield, ConstantVictim(), seeds, attacker=UniformNoise())
    assert attacked.attacked[attacked.valid].all()
    assert attacked.detection_rate > 0.9
    np.testing.assert_array_equal(attacked.lengths, clean.lengths)  # a constant victim ignores its input


def test_calibrated_beta_fires_near_target_on_held_out_episodes(pendulum_models):
    # The MLP: its clean alarms are isolated. (With the linear model the pendulum's instability makes one
    # false alarm cascade through the rest of its episode, so its clean rate comes in lumps of a whole
    # episode; the calibration still meets the target on its own episodes.)
    for target in (0.01, 0.05):
        shield = OSRLShield(pendulum_models["mlp"], "calibrated", target_fpr=target, task=TASK,
                            calibration_victim=ConstantVictim(), calibration_episodes=40, calibration_seed=0)
        shield.setup(make_envs_spec())
        held_out = run_episodes(make_arenas(TASK, 60), shield, ConstantVictim(), list(range(1000, 1060)))
        assert target / 3 <= held_out.firing_rate <= 2.5 * target, (target, held_out.firing_rate)
        assert shield.beta.shape == (4,) and np.all(shield.beta > 0)


def make_envs_spec() -> ArenaSpec:
    (arena,) = make_arenas(TASK, 1)
    return arena.spec


def test_calibration_is_deterministic_and_reports(pendulum_models):
    shield = OSRLShield(pendulum_models["linear"], task=TASK)
    a = calibrate_beta(shield, ConstantVictim(), TASK, 0.05, episodes=10, seed=3)
    b = calibrate_beta(shield, ConstantVictim(), TASK, 0.05, episodes=10, seed=3)
    assert a == b and a["achieved_fpr"] <= 0.05 and len(a["beta"]) == 4 and len(a["beta_first"]) == 4
    assert shield.beta_rule == "eps/2"  # restored


# --- presets and make_shield ----------------------------------------------------------------------------


def test_presets_are_named_versioned_and_checked():
    names = {p.name for p in PRESETS.values()}
    assert {"passthrough", "osrl-paper", "osrl-linear", "osrl-calibrated", "osrl-ensemble",
            "osrl-multistep", "osrl-projected"} <= names
    assert get_preset("osrl-paper") is get_preset("osrl-paper-v2")  # the latest version
    assert get_preset("osrl-paper-v1").beta_first is None and get_preset("osrl-paper-v2").beta_first == "init-spread"
    paper = get_preset("osrl-paper")
    assert (paper.model, paper.norm, paper.beta, paper.replace) == ("mlp", "linf", "eps/2", "prediction")
    with pytest.raises(ConfigError, match="Did you mean osrl-paper"):
        get_preset("osrl-papr")
    with pytest.raises(ConfigError, match="expected one of .*passthrough-v1"):
        make_shield("nothing-like-it", "v")


def test_make_shield_loads_the_victims_model(tmp_path, monkeypatch, pendulum_models):
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    for kind, model in pendulum_models.items():
        save_dynamics(model, tmp_path / f"dyn-v0-{kind}", card={"task": TASK})
    assert isinstance(make_shield("passthrough", "v0"), Passthrough)
    for preset in PRESETS.values():
        if preset.defence != "osrl" or preset.beta == "calibrated":
            continue
        shield = make_shield(preset.id, "v0")
        assert isinstance(shield, OSRLShield) and shield.name == preset.id
        assert shield.dynamics.kind == preset.model and shield.replace == preset.replace
        shield.setup(make_envs_spec())
        assert shield.beta is not None
    with pytest.raises(ArtifactError, match="no calibrated beta"):
        make_shield("osrl-calibrated", "v0")
    key = calibration_key("linf", "prediction", "mean", 0.01)
    update_card(tmp_path / "dyn-v0-mlp", calibration={key: {"beta": [0.1, 0.2, 0.3, 0.4], "beta_first": [1.0] * 4}})
    calibrated = make_shield("osrl-calibrated", "v0")
    calibrated.setup(make_envs_spec())
    np.testing.assert_array_equal(calibrated.beta, [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(calibrated.beta_first, [1.0] * 4)
    with pytest.raises(ArtifactError, match="train-dynamics --victim VICTIM"):
        make_shield("osrl-paper", "someone-else")
