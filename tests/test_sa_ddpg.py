"""SA_DDPG's released agents: importer and loader, observation layouts, the ``scale`` eps unit, SA_DDPG's
attacks (RS above all) and the OSRL shield's scaled residual."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import one_line_exit_2
from osrl_arena import NoAttack, Passthrough, UniformNoise, play_episode
from osrl_arena.agents import ArenaSpec
from osrl_arena.attacks import make_attacker
from osrl_arena.attacks.common import InBounds
from osrl_arena.cli import main
from osrl_arena.dynamics import LinearDynamics
from osrl_arena.env import ArenaEnv, resolve_eps
from osrl_arena.errors import ArenaError, ArtifactError
from osrl_arena.shields import OSRLShield
from osrl_arena.victims import load_victim
from osrl_arena.victims.deeprl import import_victim, load_sarsa_critic


def _fake_agent(path: Path, n: int, m: int, seed: int = 0) -> Path:
    """A DeepRL state dict of SA_DDPG's layout with small random layers (8, 6)."""
    g = torch.Generator().manual_seed(seed)
    sizes = {"fc_action": [(8, n), (6, 8), (m, 6)], "fc_critic": [(8, n + m), (6, 8), (1, 6)]}
    state = {}
    for net, shapes in sizes.items():
        for i, (out, inp) in zip((0, 2, 4), shapes):
            state[f"{net}.{i}.weight"] = torch.randn(out, inp, generator=g) * 0.3
            state[f"{net}.{i}.bias"] = torch.randn(out, generator=g) * 0.1
    torch.save(state, path)
    return path


def _fake_config(path: Path, n: int, m: int, zero: tuple[int, ...] = ()) -> Path:
    std = [0.0 if i in zero else 0.1 * (i + 1) for i in range(n)]
    cfg = {
        "data_config": {"method": "mean_std", "state_mean": [0.0] * n, "state_std": std, "action_mean": [0.0] * m,
                        "action_std": [0.5] * m},
        "test_config": {"attack_params": {"eps": 0.3, "sarsa_action_ratio": 0.9}},
    }
    path.write_text(json.dumps(cfg))
    return path


@pytest.fixture()
def imported(tmp_path: Path) -> Path:
    src = _fake_agent(tmp_path / "model_best.model", 4, 1)
    sarsa = _fake_agent(tmp_path / "model_best.model_sarsa_0_0.02_10000.0_10000.0_0.3", 4, 1)
    # The Sarsa file carries the agent's actor: copy it over.
    a, s = torch.load(src, weights_only=True), torch.load(sarsa, weights_only=True)
    s.update({k: v for k, v in a.items() if k.startswith("fc_action")})
    torch.save(s, sarsa)
    cfg = _fake_config(tmp_path / "cfg.json", 4, 1, zero=(1,))
    return import_victim(src, cfg, "fake-ip", "InvertedPendulum-v5", "vanilla", sarsa=sarsa, episodes=2,
                         policies=tmp_path / "policies", origin={"repository": "example/fake", "commit": "0" * 40})


# --------------------------------------------------------------------------------- importer and loader


def test_import_writes_the_original_bytes_and_a_card(imported: Path, tmp_path: Path):
    card = json.loads(imported.read_text())
    model = imported.with_suffix(".model")
    assert model.read_bytes() == (tmp_path / "model_best.model").read_bytes()
    assert card["kind"] == "vanilla" and card["algo"] == "ddpg" and card["task"] == "InvertedPendulum-v5"
    assert card["obs_scale"] == pytest.approx([0.1, 0.0, 0.3, 0.4])
    assert card["origin"]["repository"] == "example/fake" and card["origin"]["sha256"] == card["sha256"]
    assert card["sarsa"]["settings"] == {"start": 0.0, "end": 0.02, "steps": 10000.0, "start_step": 10000.0, "reg": 0.3}
    assert card["natural_return"]["episodes"] == 2 and card["attack"]["eps"] == 0.3
    victim = load_victim(model)
    assert victim.task == "InvertedPendulum-v5" and victim.critic is not None
    # actor = clip(tanh(MLP(x))), differentiable; critic on concat(obs, act)
    state = torch.load(model, weights_only=True)
    x = torch.randn(5, 4)
    h = torch.relu(x @ state["fc_action.0.weight"].T + state["fc_action.0.bias"])
    h = torch.relu(h @ state["fc_action.2.weight"].T + state["fc_action.2.bias"])
    expected = torch.tanh(h @ state["fc_action.4.weight"].T + state["fc_action.4.bias"])
    torch.testing.assert_close(victim.actor(x), expected)
    xg = x.clone().requires_grad_(True)
    victim.critic(xg, victim.actor(xg)).sum().backward()
    assert torch.count_nonzero(xg.grad) > 0
    assert load_sarsa_critic(victim)(x, expected).shape == (5, 1)


def test_tampered_file_is_refused_in_one_line(imported: Path, capsys):
    model = imported.with_suffix(".model")
    raw = bytearray(model.read_bytes())
    raw[-9] ^= 0xFF
    model.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="sha256"):
        load_victim(model)
    one_line_exit_2(capsys, ["evaluate-victim", str(model)], "evaluate-victim", "sha256")


def test_truncated_file_is_refused_in_one_line(tmp_path: Path, capsys):
    src = _fake_agent(tmp_path / "model_best.model", 4, 1)
    src.write_bytes(src.read_bytes()[:300])
    cfg = _fake_config(tmp_path / "cfg.json", 4, 1)
    one_line_exit_2(capsys, ["import-victim", str(src), "--config", str(cfg), "--name", "x", "--task",
                              "InvertedPendulum-v5", "--kind", "vanilla", "--policies", str(tmp_path / "p")],
                     "truncated or corrupt")
    assert not (tmp_path / "p").exists() or not any((tmp_path / "p").iterdir())


def test_pickled_code_is_never_run(tmp_path: Path, capsys):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    src = tmp_path / "model_best.model"
    src.write_bytes(pickle.dumps({"fc_action.0.weight": Payload()}))
    cfg = _fake_config(tmp_path / "cfg.json", 4, 1)
    one_line_exit_2(capsys, ["import-victim", str(src), "--config", str(cfg), "--name", "x", "--task",
                              "InvertedPendulum-v5", "--kind", "vanilla", "--policies", str(tmp_path / "p")])
    assert not marker.exists()


def test_wrong_task_is_refused_in_one_line(tmp_path: Path, capsys):
    src = _fake_agent(tmp_path / "model_best.model", 4, 1)
    cfg = _fake_config(tmp_path / "cfg.json", 11, 3)
    one_line_exit_2(capsys, ["import-victim", str(src), "--config", str(cfg), "--name", "x", "--task", "Hopper-v5",
                              "--kind", "vanilla", "--policies", str(tmp_path / "p")],
                     "observations (4,)", "Hopper-v5 has observations (11,)")


def test_wrong_layout_is_refused_naming_the_layout_that_fits(tmp_path: Path, capsys):
    src = _fake_agent(tmp_path / "model_best.model", 11, 2)  # Reacher-v2's 11 features
    cfg = _fake_config(tmp_path / "cfg.json", 11, 2)
    one_line_exit_2(capsys, ["import-victim", str(src), "--config", str(cfg), "--name", "x", "--task", "Reacher-v5",
                              "--kind", "vanilla", "--policies", str(tmp_path / "p")], "sa_ddpg/Reacher-v5")
    # and a shipped victim of the v2 layout refuses the plain task when the arena sets it up
    victim = load_victim("zhang2020-ddpg-reacher")
    with pytest.raises(ArtifactError, match="sa_ddpg/Reacher-v5"):
        play_episode(NoAttack(), Passthrough(), victim, seed=0, task="Reacher-v5", eps=0.1)


@pytest.mark.parametrize("task, zeros, n", [("sa_ddpg/Ant-v5", 84, 111), ("sa_ddpg/Reacher-v5", 1, 11)])
def test_layout_variants_append_zeros_to_the_v5_observation(task: str, zeros: int, n: int):
    import gymnasium as gym

    base = gym.make(task.split("/")[1], **({"include_cfrc_ext_in_observation": False} if "Ant" in task else {}))
    variant = gym.make(task)
    x0, _ = base.reset(seed=3)
    y0, _ = variant.reset(seed=3)
    assert y0.shape == (n,) and variant.observation_space.shape == (n,)
    np.testing.assert_array_equal(y0[: n - zeros], x0)
    np.testing.assert_array_equal(y0[n - zeros:], 0.0)
    a = variant.action_space.sample()
    x1, r1, *_ = base.step(a)
    y1, r2, *_ = variant.step(a)
    np.testing.assert_array_equal(y1[: n - zeros], x1)
    assert r1 == r2


# ----------------------------------------------------------------------------------------- eps unit


def test_scale_unit_budget_is_eps_times_scale_exactly_and_zero_scale_untouched():
    scale = np.array([0.07, 0.0, 0.12, 0.0])
    np.testing.assert_array_equal(resolve_eps(0.3, 4, "scale", obs_scale=scale), 0.3 * scale)
    with pytest.raises(ArenaError, match="obs_scale"):
        resolve_eps(0.3, 4, "scale")
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=0.3, eps_unit="scale", obs_scale=scale)
    assert arena.spec.eps_unit == "scale"
    rec = play_episode(InBounds(UniformNoise()), Passthrough(), ConstantProbe(), seed=1, env=arena,
                       record_trajectory=True)
    d = np.abs(rec.trajectory["perturbed_obs"] - rec.trajectory["true_obs"])
    assert np.all(d <= 0.3 * scale)
    np.testing.assert_array_equal(d[:, [1, 3]], 0.0)
    assert d[:, 0].max() > 0.5 * 0.3 * 0.07  # the others are perturbed


class ConstantProbe(Passthrough):
    """A victim that does nothing, to watch the threat model."""

    role = "victim"

    def act(self, obs):
        return np.zeros((obs.shape[0], 1))


# --------------------------------------------------------------------------------- shield's residual


def test_osrl_beta_is_half_eps_in_the_scaled_units_and_skips_zero_scale_features():
    unit = np.array([0.1, 0.0, 2.0])
    eps = 0.4 * unit
    spec = ArenaSpec(task="toy", obs_dim=3, act_dim=1, eps=eps, low=np.full(3, -np.inf), high=np.full(3, np.inf),
                     act_low=-np.ones(1), act_high=np.ones(1), max_episode_steps=10, eps_unit="scale", unit=unit)
    model = LinearDynamics(3, 1)
    with torch.no_grad():
        model.A.copy_(torch.eye(3))
        model.B.zero_()
    shield = OSRLShield(model, beta="eps/2")
    shield.setup(spec)
    shield.reset([0, 1, 2, 3])
    np.testing.assert_allclose(shield.beta, [0.02, np.inf, 0.4])
    last = np.zeros((4, 3))
    x_tilde = np.array([[0.019, 0, 0], [0.021, 0, 0], [0, 5.0, 0], [0, 0, 0.41]])  # residual / unit vs eps/2 = 0.2
    obs = np.hstack([x_tilde, last, np.zeros((4, 1)), np.zeros((4, 1))])
    shield.act(obs)
    np.testing.assert_array_equal(shield.detected, [False, True, False, True])


# ---------------------------------------------------------------------------------------------- attacks


def _states(victim, task: str, n: int, seed: int) -> np.ndarray:
    rec = play_episode(NoAttack(), Passthrough(), victim, seed=seed, task=task, eps=0.0, record_trajectory=True)
    x = rec.trajectory["true_obs"]
    return x[np.linspace(0, len(x) - 1, n).astype(int)]


def test_rs_lowers_the_robust_q_at_least_as_much_as_the_critic_attack():
    victim = load_victim("zhang2020-ddpg-hopper")
    arena = ArenaEnv(task="Hopper-v5", eps=0.075, eps_unit="scale", obs_scale=victim.card["obs_scale"])
    spec = arena.spec
    x = _states(victim, "Hopper-v5", 32, seed=123)  # held out: not a seed of the card's episodes
    q_rs = load_sarsa_critic(victim)
    obs = np.hstack([x, np.zeros((len(x), 2)), np.ones((len(x), 1))])  # every row may be attacked
    q = {}
    for name in ("none", "sa-critic", "rs", "uniform"):
        attacker = make_attacker(name, victim)
        attacker.setup(spec)
        attacker.reset(list(range(len(x))))
        a = attacker.act(obs)
        assert np.all(np.abs(a * spec.eps) <= spec.eps + 1e-12)
        xt = torch.as_tensor(x + spec.eps * a, dtype=torch.float32)
        with torch.no_grad():
            q[name] = q_rs(torch.as_tensor(x, dtype=torch.float32), victim.actor(xt)).mean().item()
    assert q["rs"] <= q["sa-critic"] and q["rs"] < q["none"] and q["rs"] < q["uniform"], q


def test_sa_ddpg_attacks_are_registered_and_play(capsys):
    victim = load_victim("zhang2020-ddpg-invertedpendulum")
    arena = ArenaEnv(task="InvertedPendulum-v5", eps=0.3, eps_unit="scale", obs_scale=victim.card["obs_scale"],
                     max_episode_steps=20)
    for name in ("sa-critic", "mad", "rs", "rs-mad", "fgsm-critic"):
        rec = play_episode(make_attacker(name, victim), Passthrough(), victim, seed=0, env=arena,
                           record_trajectory=True)
        d = np.abs(rec.trajectory["perturbed_obs"] - rec.trajectory["true_obs"])
        assert rec.attacked_steps == rec.length and np.all(d <= arena.spec.eps), name
    assert make_attacker("rs-mad", victim).ratio == victim.card["attack"]["sarsa_action_ratio"]


# ------------------------------------------------------------------------------------------ train-sarsa


def test_interval_bounds_contain_every_point_of_the_box():
    from osrl_arena.victims.sarsa import _critic, interval_bounds

    net = _critic(5, (16, 8), seed=0)
    g = torch.Generator().manual_seed(1)
    center = torch.randn(4, 5, generator=g)
    radius = torch.rand(4, 5, generator=g) * 0.3
    lb, ub = interval_bounds(net, center - radius, center + radius)
    for _ in range(200):
        x = center + (2 * torch.rand(4, 5, generator=g) - 1) * radius
        y = net(x)
        assert torch.all(lb <= y + 1e-6) and torch.all(y <= ub + 1e-6)


def test_train_sarsa_resumes_to_the_same_critic_and_ships(tmp_path: Path, monkeypatch, capsys):
    import osrl_arena.victims.sarsa as sarsa

    victim = load_victim("zhang2020-ddpg-invertedpendulum")
    cfg = sarsa.SarsaConfig(victim="zhang2020-ddpg-invertedpendulum", sample_size=1500, num_steps=60, checkpoint_every=20,
                            action_eps_start_step=10, action_eps_steps=20, action_eps_end=0.02, reg=0.3, hidden=(32, 16))
    whole = sarsa.train_sarsa(cfg, tmp_path / "whole", victim=victim, log=lambda *_: None)

    real = sarsa.write_atomically
    calls = {"n": 0}

    def dies_after_the_first_checkpoint(files):
        real(files)
        calls["n"] += 1
        if calls["n"] == 2:  # replay, then state at step 20
            raise KeyboardInterrupt

    monkeypatch.setattr(sarsa, "write_atomically", dies_after_the_first_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        sarsa.train_sarsa(cfg, tmp_path / "cut", victim=victim, log=lambda *_: None)
    monkeypatch.setattr(sarsa, "write_atomically", real)
    said = []
    cut = sarsa.train_sarsa(cfg, tmp_path / "cut", victim=victim, log=said.append)
    assert said == ["resumed at critic step 20 of 60"]
    assert cut.with_name("sarsa.model").read_bytes() == whole.with_name("sarsa.model").read_bytes()
    with pytest.raises(ArenaError, match="other settings"):
        sarsa.train_sarsa(sarsa.SarsaConfig(**{**cfg.__dict__, "num_steps": 80}), tmp_path / "cut", victim=victim)
    # shipped beside a copy of the victim, the rs attacker uses it
    pol = tmp_path / "policies"
    pol.mkdir()
    for suffix in (".model", ".json"):
        (pol / f"v{suffix}").write_bytes(victim.path.with_suffix(suffix).read_bytes())
    card = json.loads((pol / "v.json").read_text())
    card.pop("sarsa")
    (pol / "v.json").write_text(json.dumps(card))
    copy = load_victim(pol / "v.model")
    sarsa.ship_sarsa(tmp_path / "whole", copy)
    critic = load_sarsa_critic(load_victim(pol / "v.model"))
    assert critic(torch.zeros(2, 4), torch.zeros(2, 1)).shape == (2, 1)


def test_play_takes_the_scale_unit(capsys):
    assert main(["play", "--victim", "zhang2020-ddpg-invertedpendulum", "--attacker", "rs", "--eps", "0.3",
                 "--eps-unit", "scale", "--max-steps", "5"]) == 0
    assert "eps=0.3 (scale units)" in capsys.readouterr().out
    one_line_exit_2(capsys, ["play", "--victim", "ddpg-invertedpendulum", "--eps-unit", "scale"], "obs_scale")
