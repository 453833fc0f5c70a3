"""Tests of osrl_arena.dynamics: data, models, training, evaluation, artifacts, train-dynamics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from osrl_arena.agents import ConstantVictim, RandomVictim
from osrl_arena.dynamics import (
    LEARNED_KINDS,
    EnsembleDynamics,
    FitConfig,
    LinearDynamics,
    MLPDynamics,
    Transitions,
    build_model,
    collect,
    concat,
    fit,
    load_dynamics,
    paper_dataset,
    read_card,
    rmse,
    save_dynamics,
    split_episodes,
)
from osrl_arena.errors import ArtifactError

torch.set_num_threads(1)

TASK = "InvertedPendulum-v5"
SMALL = FitConfig(hidden=(64, 64), max_epochs=60, patience=10, members=3, horizon=5, multistep_epochs=10)


def linear_toy(seed: int = 0, episodes: int = 40, steps: int = 25) -> tuple[Transitions, tuple[np.ndarray, ...]]:
    """Episodes of x' = A x + B a + c (stable A) under uniform random actions."""
    rng = np.random.default_rng(seed)
    a_mat = np.array([[0.9, 0.1, 0.0], [-0.1, 0.9, 0.05], [0.0, 0.0, 0.95]])
    b_mat = rng.normal(size=(3, 2)) * 0.3
    c = np.array([0.1, -0.05, 0.02])
    obs, act, nxt, ep, init = [], [], [], [], []
    for e in range(episodes):
        x = rng.uniform(-1, 1, 3)
        init.append(x.copy())
        for _ in range(steps):
            a = rng.uniform(-1, 1, 2)
            y = a_mat @ x + b_mat @ a + c
            obs.append(x), act.append(a), nxt.append(y), ep.append(e)
            x = y
    data = Transitions(np.array(obs), np.array(act), np.array(nxt), np.array(ep), np.array(init),
                       np.array(["random"] * episodes))
    return data, (a_mat, b_mat, c)


@pytest.fixture(scope="module")
def toy():
    data, true = linear_toy()
    return split_episodes(data, seed=0), true


@pytest.fixture(scope="module")
def fitted(toy):
    (train, val, _), _ = toy
    return {kind: fit(kind, train, val, seed=0, config=SMALL)[0] for kind in LEARNED_KINDS}  # sim: tests/test_sim_dynamics.py


# --- data ---------------------------------------------------------------------------------------------


def test_collect_records_consistent_episodes():
    data = collect(TASK, ConstantVictim(), episodes=6, seed=3, n_envs=4)
    assert data.n_episodes == 6 and data.obs_dim == 4 and data.act_dim == 1
    for e in range(6):
        rows = np.flatnonzero(data.episode == e)
        assert len(rows) > 0 and np.all(np.diff(rows) == 1)
        np.testing.assert_array_equal(data.obs[rows[0]], data.initial_obs[e])
        np.testing.assert_array_equal(data.obs[rows[1:]], data.next_obs[rows[:-1]])
    np.testing.assert_array_equal(data.act, 0.0)


def test_collect_is_deterministic_and_seed_dependent():
    a = collect(TASK, RandomVictim(), episodes=5, seed=1)
    b = collect(TASK, RandomVictim(), episodes=5, seed=1)
    c = collect(TASK, RandomVictim(), episodes=5, seed=2)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.act, b.act)
    assert len(a) != len(c) or not np.array_equal(a.act, c.act)
    assert np.all(np.abs(a.act) <= 3.0)  # clipped into InvertedPendulum's [-3, 3]
    np.testing.assert_array_equal(a.act, a.act.astype(np.float32))  # recorded as run: the action space's dtype
    # The lockstep width is speed only: each episode's env and policy rows are seeded from the episode.
    wide = collect(TASK, RandomVictim(), episodes=5, seed=1, n_envs=2)
    for k in ("obs", "act", "next_obs", "episode", "initial_obs"):
        np.testing.assert_array_equal(getattr(wide, k), getattr(a, k))


def test_collect_refuses_bad_actions():
    class Wrong:
        name = "wrong"

        def act(self, obs):
            return np.zeros((obs.shape[0], 5))

    with pytest.raises(ValueError, match=r"'victim' returned an action of shape \(5,\); expected \(1,\)"):
        collect(TASK, Wrong(), episodes=1, seed=0)


def test_paper_dataset_and_stratified_split():
    data = paper_dataset(TASK, ConstantVictim(), episodes=10, seed=0)
    assert sorted(set(data.source.tolist())) == ["random", "victim"] and data.n_episodes == 20
    train, val, test = split_episodes(data, seed=0)
    assert train.n_episodes + val.n_episodes + test.n_episodes == 20
    assert len(train) + len(val) + len(test) == len(data)
    for part in (val, test):
        assert (part.source == "victim").sum() == 1 and (part.source == "random").sum() == 1
    # Whole episodes: every initial observation lands in exactly one split.
    inits = np.concatenate([train.initial_obs, val.initial_obs, test.initial_obs])
    assert len(np.unique(inits, axis=0)) == 20


def test_concat_renumbers_episodes(toy):
    (train, val, _), _ = toy
    both = concat(train, val)
    assert both.n_episodes == train.n_episodes + val.n_episodes
    assert both.episode[-1] == both.n_episodes - 1


# --- models and training -------------------------------------------------------------------------------


def test_linear_is_exact_on_a_linear_system(toy, fitted):
    (_, _, test), (a_mat, b_mat, c) = toy
    model = fitted["linear"]
    np.testing.assert_allclose(model.A.detach().numpy(), a_mat, atol=1e-5)
    np.testing.assert_allclose(model.B.detach().numpy(), b_mat, atol=1e-5)
    np.testing.assert_allclose(model.c.detach().numpy(), c, atol=1e-5)
    scores = rmse(model, test)
    assert scores["h1"]["overall"] < 1e-5 and scores["h10"]["overall"] < 1e-4


@pytest.mark.parametrize("kind", ["mlp", "ensemble", "multistep"])
def test_neural_models_fit_a_linear_system(toy, fitted, kind):
    (_, _, test), _ = toy
    scores = rmse(fitted[kind], test)
    # Errors relative to each feature's spread: a few percent after a small training budget.
    assert scores["h1"]["overall_normalised"] < 0.05
    assert scores["h10"]["overall_normalised"] < 0.1


def test_predict_is_batched_and_differentiable(fitted):
    for model in fitted.values():
        obs = torch.zeros(7, 3, requires_grad=True)
        out = model.predict(obs, torch.zeros(7, 2))
        assert out.shape == (7, 3)
        out.sum().backward()
        assert obs.grad is not None and torch.isfinite(obs.grad).all()
        assert model.rollout(torch.zeros(2, 3), torch.zeros(2, 4, 2)).shape == (2, 4, 3)


def test_ensemble_mean_and_disagreement(fitted):
    model = fitted["ensemble"]
    assert isinstance(model, EnsembleDynamics) and model.members == 3
    obs, act = torch.randn(5, 3), torch.randn(5, 2)
    members = model.member_predictions(obs, act)
    torch.testing.assert_close(model.predict(obs, act), members.mean(0))
    d = model.disagreement(obs, act)
    assert d.shape == (5,) and (d >= 0).all() and (d > 0).any()
    assert torch.isfinite(model.disagreement_ref)
    # Far outside the data the members disagree more than on it.
    assert model.disagreement(obs * 50, act).mean() > d.mean()


def test_training_is_deterministic(toy):
    (train, val, _), _ = toy
    cfg = FitConfig(hidden=(16,), max_epochs=3, members=2)
    for kind in ("mlp", "ensemble"):
        a, b = fit(kind, train, val, seed=5, config=cfg)[0], fit(kind, train, val, seed=5, config=cfg)[0]
        c = fit(kind, train, val, seed=6, config=cfg)[0]
        for (name, x), y, z in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)
        assert any(not torch.equal(x, z) for x, z in zip(a.parameters(), c.parameters()))


def test_bad_kind_and_config_are_explained(toy):
    (train, val, _), _ = toy
    with pytest.raises(ValueError, match="expected one of linear, mlp, ensemble, multistep"):
        fit("lstm", train, val)
    with pytest.raises(ValueError, match="patience must be >= 1, got 0"):
        FitConfig(patience=0)
    with pytest.raises(ValueError, match="obs .B, 3."):
        LinearDynamics(3, 2).predict(torch.zeros(2, 4), torch.zeros(2, 2))


# --- evaluation ----------------------------------------------------------------------------------------


def test_rmse_on_a_hand_made_case():
    # Truth: x_t = x_{t-1} + 1 per feature; the model predicts "no change" (A = I, B = 0, c = 0), so the
    # h-step open-loop error is exactly h in every feature.
    steps, episodes = 12, 2
    obs = np.concatenate([np.arange(steps, dtype=float)[:, None].repeat(2, 1)] * episodes)
    data = Transitions(obs, np.zeros((steps * episodes, 1)), obs + 1.0, np.repeat(np.arange(episodes), steps),
                       np.zeros((episodes, 2)), np.array(["victim"] * episodes))
    scores = rmse(LinearDynamics(2, 1), data, horizons=(1, 10, 13))
    np.testing.assert_allclose(scores["h1"]["per_feature"], [1.0, 1.0])
    assert scores["h1"]["windows"] == 24 and scores["h1"]["overall"] == pytest.approx(1.0)
    np.testing.assert_allclose(scores["h10"]["per_feature"], [10.0, 10.0], rtol=1e-6)
    assert scores["h10"]["windows"] == 2 * (steps - 9)
    assert scores["h13"]["windows"] == 0 and np.isnan(scores["h13"]["overall"])


# --- artifacts -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", LEARNED_KINDS)
def test_save_load_round_trip(tmp_path, fitted, kind):
    model = fitted[kind]
    pt, js = save_dynamics(model, tmp_path / f"dyn-toy-{kind}", card={"task": "toy"})
    loaded, card = load_dynamics(pt)
    assert type(loaded) is type(model) and card["task"] == "toy" and card["model"]["kind"] == kind
    obs, act = torch.randn(4, 3), torch.randn(4, 2)
    torch.testing.assert_close(loaded.predict(obs, act), model.predict(obs, act), rtol=0, atol=0)
    assert set(card["normalisation"]) >= {"obs_mean", "obs_std", "delta_mean", "delta_std"}
    assert json.loads(js.read_text())["sha256"] == card["sha256"]
    # The weights file holds tensors only.
    assert all(isinstance(v, torch.Tensor) for v in torch.load(pt, weights_only=True).values())


def test_tampered_truncated_and_mismatched_files_are_refused(tmp_path, fitted):
    pt, js = save_dynamics(fitted["mlp"], tmp_path / "dyn-toy-mlp")
    blob = bytearray(pt.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    pt.write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="sha256 .* does not match"):
        load_dynamics(pt)
    pt.write_bytes(bytes(blob[:100]))
    with pytest.raises(ArtifactError, match="modified or truncated"):
        load_dynamics(js)
    # A card whose model does not fit the (untampered) weights.
    pt, js = save_dynamics(fitted["mlp"], tmp_path / "dyn-toy2-mlp")
    card = json.loads(js.read_text())
    card["model"]["hidden"] = [8, 8]
    js.write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match="do not fit the card's model"):
        load_dynamics(pt)
    with pytest.raises(ArtifactError, match="train-dynamics"):
        read_card(tmp_path / "dyn-missing-mlp")


def test_build_model_from_config():
    model = build_model({"kind": "multistep", "obs_dim": 3, "act_dim": 2, "hidden": [8], "horizon": 4})
    assert model.kind == "multistep" and model.horizon == 4
    assert isinstance(build_model(MLPDynamics(3, 2, (8,)).config()), MLPDynamics)
    with pytest.raises(ValueError, match="unknown dynamics kind 'gp'"):
        build_model({"kind": "gp", "obs_dim": 3, "act_dim": 2})


# --- train-dynamics ------------------------------------------------------------------------------------


def test_train_dynamics_script_smoke(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "train_dynamics.py"
    spec = importlib.util.spec_from_file_location("train_dynamics_script", script)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))  # the script imports cleanly
    from osrl_arena.cli.dynamics import main

    argv = ["--victim", f"constant-{TASK}", "--kind", "linear", "--episodes", "6", "--out", str(tmp_path),
            "--run", str(tmp_path / "run"), "--calibration-episodes", "3", "--detection-episodes", "2", "--max-episode-steps", "30"]
    assert main(argv) == 0
    card = read_card(tmp_path / f"dyn-constant-{TASK}-linear")
    assert card["command"].startswith("python scripts/train_dynamics.py --victim")
    assert card["data"]["all"]["victim_episodes"] == 6 and card["data"]["all"]["random_episodes"] == 6
    assert set(card["rmse_test"]) == {"h1", "h10"} and len(card["rmse_test"]["h1"]["per_feature"]) == 4
    (cal,) = card["calibration"].values()
    assert len(cal["beta"]) == 4 and cal["achieved_fpr"] <= 0.01
    assert [row["eps"] for row in card["detection"]["uniform"]["eps/2"]] == [0.3, 1.5, 5.0]
    load_dynamics(tmp_path / f"dyn-constant-{TASK}-linear")  # hash still valid after the card update
    assert main(["--victim", "nobody-at-all", "--out", str(tmp_path), "--run", str(tmp_path / "r2")]) == 2
    assert "nobody-at-all" in capsys.readouterr().err


def test_check_dynamics_reproduces_flags_and_updates_a_card(tmp_path, capsys):
    import json

    from osrl_arena.cli import main as cli_main
    from osrl_arena.cli.dynamics import main

    argv = ["--victim", f"constant-{TASK}", "--kind", "linear", "--episodes", "4", "--out", str(tmp_path),
            "--run", str(tmp_path / "run"), "--calibration-episodes", "2", "--detection-episodes", "2", "--max-episode-steps", "20"]
    assert main(argv) == 0
    stem = tmp_path / f"dyn-constant-{TASK}-linear"
    js = stem.with_suffix(".json")
    card = json.loads(js.read_text())
    assert {"mujoco", "gymnasium", "torch"} <= set(card["versions"])  # a card records every package
    capsys.readouterr()
    assert cli_main(["check-dynamics", str(stem)]) == 0  # the card's own settings reproduce its figures
    out = capsys.readouterr().out
    assert "as on the card" in out and "0 differ from the card" in out
    card["detection"]["uniform"]["eps/2"][0]["tpr"] += 0.25
    js.write_text(json.dumps(card))
    assert cli_main(["check-dynamics", str(stem)]) == 1
    assert "uniform eps/2 eps 0.3: tpr" in capsys.readouterr().out
    assert cli_main(["check-dynamics", str(stem), "--update-card"]) == 0
    assert cli_main(["check-dynamics", str(stem)]) == 0
    load_dynamics(stem)  # the weights' hash still holds
    card = json.loads(js.read_text())
    card["versions"]["numpy"] = "0.0.1"
    js.write_text(json.dumps(card))
    before = js.read_bytes()
    capsys.readouterr()
    assert cli_main(["check-dynamics", str(stem), "--update-card"]) == 2  # refused before measuring
    err = capsys.readouterr().err
    assert "numpy 0.0.1 (card)" in err and len(err.strip().splitlines()) == 1
    assert js.read_bytes() == before


def test_cli_registers_train_dynamics():
    from osrl_arena.cli import build_parser

    args = build_parser().parse_args(["train-dynamics", "--victim", "v", "--kind", "mlp", "--episodes", "3"])
    assert args.kind == "mlp" and args.episodes == 3 and args.seed == 0 and callable(args.run)
    assert args.run_dir is None  # run() makes it runs/dynamics/v-seed0


@pytest.mark.slow
def test_train_dynamics_all_kinds_on_the_shipped_victim(tmp_path, monkeypatch):
    """The whole pipeline with a real SB3 victim (FGSM detection included); about a minute."""
    from osrl_arena.cli.dynamics import TrainDynamicsConfig, train_dynamics
    from osrl_arena.shields import make_shield

    victims = pytest.importorskip("osrl_arena.victims")
    if "ddpg-invertedpendulum" not in victims.shipped_victims():
        pytest.skip("policies/ddpg-invertedpendulum not shipped")
    cfg = TrainDynamicsConfig(victim="ddpg-invertedpendulum", kind="all", episodes=4, out=str(tmp_path),
                              max_epochs=5, hidden=(32, 32), members=2, horizon=4, calibration_episodes=4,
                              detection_episodes=2, max_episode_steps=200, command="test")
    cards = train_dynamics(cfg, log=lambda *_: None)
    assert len(cards) == 4
    for path in cards:
        card = read_card(path)
        assert {"uniform", "fgsm-action"} <= set(card["detection"])
        assert all(0.0 <= row["tpr"] <= 1.0 for row in card["detection"]["fgsm-action"]["eps/2"])
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path))
    assert len(make_shield("osrl-calibrated", "ddpg-invertedpendulum").beta_rule) == 4
