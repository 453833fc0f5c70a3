"""Tests of osrl_arena.victims: safe SB3 loading, differentiable actors/critics, cards, shipping, the CLI.

Five tiny SB3 models (DDPG, TD3, SAC, A2C on Pendulum-v1; PPO with VecNormalize on InvertedPendulum-v5)
are trained once per session for a few hundred steps: enough for non-trivial weights, a few seconds.
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import shutil
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from osrl_arena.agents import ArenaSpec
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.victims import SB3Victim, evaluate_victim, load_victim, policies_dir, ship_victim, shipped_victims
from osrl_arena.victims.sb3 import card_matches

REPO = Path(__file__).resolve().parents[1]
ALGOS = ("ddpg", "td3", "sac", "ppo", "a2c")
CARD_FIELDS = (
    "name", "task", "algo", "activation", "net_arch", "hyperparameters", "timesteps", "seed", "wall_time_s",
    "command", "natural_return", "obs_shape", "action_shape", "action_low", "action_high", "sha256",
    "versions", "notes",
)


@dataclass
class Trained:
    algo: str
    task: str
    model: Any
    zip: Path
    obs_norm: dict[str, Any] | None = None

    def sb3_predict(self, obs: np.ndarray) -> np.ndarray:
        """SB3's own deterministic action, with VecNormalize's transform when there is one."""
        if self.obs_norm is not None:
            n = self.obs_norm
            obs = np.clip((obs - n["obs_mean"]) / np.sqrt(np.asarray(n["obs_var"]) + n["obs_epsilon"]),
                          -n["clip_obs"], n["clip_obs"])
        return self.model.predict(obs, deterministic=True)[0]


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Trained]:
    """One small model per algorithm, saved with SB3's own ``save``."""
    from stable_baselines3 import A2C, DDPG, PPO, SAC, TD3
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("trained")
    off = dict(learning_starts=100, buffer_size=1000, batch_size=32, seed=0, device="cpu")
    specs = {
        "ddpg": (DDPG, dict(policy_kwargs=dict(net_arch=[32, 32]), **off)),
        # Non-default activation and unequal layers: both must be read from the zip, not assumed.
        "td3": (TD3, dict(policy_kwargs=dict(net_arch=[32, 16], activation_fn=torch.nn.Tanh), **off)),
        "sac": (SAC, dict(policy_kwargs=dict(net_arch=[32, 32]), **off)),
        "a2c": (A2C, dict(n_steps=8, policy_kwargs=dict(net_arch=[24]), seed=0, device="cpu")),
    }
    out: dict[str, Trained] = {}
    for algo, (cls, kwargs) in specs.items():
        model = cls("MlpPolicy", gym.make("Pendulum-v1"), **kwargs)
        model.learn(300)
        model.save(folder / f"{algo}.zip")
        out[algo] = Trained(algo, "Pendulum-v1", model, folder / f"{algo}.zip")
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("InvertedPendulum-v5")]), norm_reward=False)
    ppo = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu",
              policy_kwargs=dict(net_arch=dict(pi=[32, 32], vf=[16])))
    ppo.learn(256)
    ppo.save(folder / "ppo.zip")
    norm = dict(obs_mean=venv.obs_rms.mean.tolist(), obs_var=venv.obs_rms.var.tolist(),
                clip_obs=float(venv.clip_obs), obs_epsilon=float(venv.epsilon))
    out["ppo"] = Trained("ppo", "InvertedPendulum-v5", ppo, folder / "ppo.zip", norm)
    return out


@pytest.fixture(scope="session")
def shipped(trained: dict[str, Trained], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A policies folder with every trained model shipped (2 evaluation episodes each)."""
    folder = tmp_path_factory.mktemp("policies")
    for algo, t in trained.items():
        ship_victim(t.zip, f"{algo}-test", t.task, algo, f"train {algo}", {"steps": 300}, 300, 0, 1.5,
                    notes="test", episodes=2, policies=folder, obs_norm=t.obs_norm)
    return folder


@pytest.fixture
def policies(shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private copy of the shipped folder, made the default policies folder."""
    folder = tmp_path / "policies"
    shutil.copytree(shipped, folder)
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(folder))
    return folder


def _states(task: str, victim: SB3Victim, n: int = 8, seed: int = 0) -> np.ndarray:
    """Observations on the victim's own trajectories (seeded)."""
    env = gym.make(task)
    obs, _ = env.reset(seed=seed)
    rows = []
    for i in range(n):
        rows.append(obs)
        obs, _, terminated, truncated, _ = env.step(victim.act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + i + 1)
    env.close()
    return np.stack(rows).astype(np.float64)


def _flip_byte(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def _check_gradient_matches_finite_differences(victim: SB3Victim, obs: np.ndarray) -> None:
    """d actor / d obs from autograd equals a central finite difference (float64 copy of the actor)."""
    x32 = torch.as_tensor(obs, dtype=torch.float32).requires_grad_(True)
    victim.actor(x32).sum().backward()
    assert x32.grad is not None and torch.count_nonzero(x32.grad) > 0
    actor64 = copy.deepcopy(victim.actor).double()
    h = 1e-6
    for row in obs:
        x = torch.as_tensor(row, dtype=torch.float64)[None]
        jac = torch.autograd.functional.jacobian(lambda z: actor64(z)[0], x)[:, 0, :].numpy()  # (M, N)
        fd = np.zeros_like(jac)
        with torch.no_grad():
            for j in range(x.shape[1]):
                e = torch.zeros_like(x)
                e[0, j] = h
                fd[:, j] = ((actor64(x + e) - actor64(x - e))[0] / (2 * h)).numpy()
        np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-6)
    # The float32 actor's gradient is the float64 one up to float32 rounding.
    x64 = torch.as_tensor(obs, dtype=torch.float64).requires_grad_(True)
    (grad64,) = torch.autograd.grad(actor64(x64).sum(), x64)
    np.testing.assert_allclose(x32.grad.numpy(), grad64.numpy(), rtol=1e-3, atol=1e-4)


def _run_cli(args: list[str], policies: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OSRL_ARENA_POLICIES": str(policies), "OSRL_ARENA_TORCH_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "osrl_arena.cli", *args], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=120)


# ------------------------------------------------------------------------------------- equivalence


@pytest.mark.parametrize("algo", ALGOS)
def test_act_equals_sb3_predict(trained: dict[str, Trained], algo: str) -> None:
    t = trained[algo]
    # From the bare zip: no card, so no VecNormalize statistics; compare with SB3's policy on the same input.
    victim = load_victim(t.zip, task=t.task, algo=algo, trust=False)
    obs = np.random.default_rng(0).uniform(-2, 2, size=(32, victim.obs_dim))
    obs = np.concatenate([obs, _states(t.task, victim)])
    got = victim.act(obs)
    assert got.dtype == np.float64 and got.shape == (len(obs), victim.act_dim)
    np.testing.assert_allclose(got, t.model.predict(obs, deterministic=True)[0], rtol=0, atol=1e-6)
    assert victim.act(obs[0]).shape == (victim.act_dim,)
    assert victim.algo == algo and victim.role == "victim"


@pytest.mark.parametrize("algo", ALGOS)
def test_shipped_act_equals_sb3_predict(trained: dict[str, Trained], policies: Path, algo: str) -> None:
    t = trained[algo]
    victim = load_victim(f"{algo}-test")
    obs = _states(t.task, victim, n=32)
    np.testing.assert_allclose(victim.act(obs), t.sb3_predict(obs), rtol=0, atol=1e-5)
    x = torch.as_tensor(obs, dtype=torch.float32)
    if algo in ("ddpg", "td3", "sac"):
        assert victim.critic is not None and victim.value is None
        act = victim.act(obs)
        q_sb3 = t.model.critic(x, torch.as_tensor(t.model.policy.scale_action(act), dtype=torch.float32))[0]
        q = victim.critic(x, torch.as_tensor(act, dtype=torch.float32))
        assert q.shape == (len(obs), 1)
        torch.testing.assert_close(q, q_sb3.detach(), rtol=1e-5, atol=1e-5)
    else:
        assert victim.critic is None and victim.value is not None
        if t.obs_norm is None:
            torch.testing.assert_close(victim.value(x), t.model.policy.predict_values(x).detach())


def test_shipped_zip_still_loads_with_sb3(trained: dict[str, Trained], policies: Path) -> None:
    from stable_baselines3 import SAC

    model = SAC.load(policies / "sac-test.zip", device="cpu")
    victim = load_victim("sac-test")
    obs = _states("Pendulum-v1", victim)
    np.testing.assert_allclose(victim.act(obs), model.predict(obs, deterministic=True)[0], atol=1e-6)
    assert (policies / "sac-test.zip").stat().st_size < trained["sac"].zip.stat().st_size / 2


@pytest.mark.parametrize("algo", ALGOS)
def test_actions_stay_in_the_action_space(policies: Path, algo: str) -> None:
    """Property: for any finite observation, however far out, the action lies within the bounds."""
    victim = load_victim(f"{algo}-test")

    @settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(arrays(np.float64, (3, victim.obs_dim), elements=st.floats(-1e6, 1e6)))
    def check(obs: np.ndarray) -> None:
        act = victim.act(obs)
        assert np.all(np.isfinite(act))
        assert np.all(act >= victim.act_low - 1e-6) and np.all(act <= victim.act_high + 1e-6)

    check()


# ----------------------------------------------------------------------------------------- cards


def test_card_fields_and_sha256(policies: Path) -> None:
    import hashlib

    for algo in ALGOS:
        card = json.loads((policies / f"{algo}-test.json").read_text())
        missing = [f for f in CARD_FIELDS if f not in card]
        assert not missing
        assert card["sha256"] == hashlib.sha256((policies / f"{algo}-test.zip").read_bytes()).hexdigest()
        assert set(card["versions"]) == {"torch", "stable_baselines3", "gymnasium", "mujoco", "numpy", "python"}
        nat = card["natural_return"]
        assert nat["episodes"] == 2 and nat["seeds"] == [0, 1] and len(nat["returns"]) == 2
    td3 = json.loads((policies / "td3-test.json").read_text())
    assert td3["activation"] == "tanh" and td3["net_arch"] == [32, 16] and td3["n_critics"] == 2
    ppo = json.loads((policies / "ppo-test.json").read_text())
    assert ppo["net_arch"] == {"pi": [32, 32], "vf": [16]} and len(ppo["obs_mean"]) == 4


def test_evaluate_reproduces_card(policies: Path) -> None:
    card = json.loads((policies / "ddpg-test.json").read_text())
    returns = evaluate_victim("ddpg-test", episodes=2)
    assert returns.shape == (2,)
    assert returns.tolist() == card["natural_return"]["returns"]
    assert card_matches(card, returns) is True
    assert card_matches(card, returns + 1.0) is False
    assert card_matches(card, evaluate_victim("ddpg-test", episodes=1, seed=5)) is None


def test_ship_refuses_existing_name_and_bad_input(trained: dict[str, Trained], policies: Path) -> None:
    t = trained["ddpg"]
    args = (t.zip, "ddpg-test", t.task, "ddpg", "cmd", {}, 300, 0, 1.0)
    with pytest.raises(ArtifactError, match="already shipped"):
        ship_victim(*args, episodes=1)
    with pytest.raises(ValueError, match="name must match"):
        ship_victim(t.zip, "bad name!", t.task, "ddpg", "cmd", {}, 300, 0, 1.0, episodes=1)
    with pytest.raises(ArtifactError, match="card says algo 'sac'"):
        ship_victim(t.zip, "other", t.task, "sac", "cmd", {}, 300, 0, 1.0, episodes=1)
    with pytest.raises(ArtifactError, match=r"\(3,\).*\(4,\)"):
        ship_victim(t.zip, "other", "InvertedPendulum-v5", "ddpg", "cmd", {}, 300, 0, 1.0, episodes=1)


# ------------------------------------------------------------------------------- refusing artifacts


def test_sha256_mismatch_refused_unless_trusted(policies: Path) -> None:
    card_path = policies / "ddpg-test.json"
    card = json.loads(card_path.read_text())
    card["sha256"] = "0" * 64
    card_path.write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match="sha256"):
        load_victim("ddpg-test")
    assert load_victim("ddpg-test", trust=True).sha256 != card["sha256"]


def test_tampered_zip_refused(policies: Path) -> None:
    _flip_byte(policies / "ddpg-test.zip")
    with pytest.raises(ArtifactError, match="modified"):
        load_victim("ddpg-test")
    with pytest.raises(ArtifactError):  # trusted, the zip's CRC (or torch's reader) still catches it
        load_victim("ddpg-test", trust=True)


def test_truncated_zip_refused(policies: Path) -> None:
    path = policies / "ddpg-test.zip"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    for trust in (False, True):
        with pytest.raises(ArtifactError, match="sha256|truncated"):
            load_victim("ddpg-test", trust=trust)
    with pytest.raises(ArtifactError, match="truncated or corrupt"):
        load_victim("ddpg-test", trust=True)


def test_wrong_task_refused(trained: dict[str, Trained], policies: Path) -> None:
    with pytest.raises(ArtifactError, match=r"shape \(3,\).*InvertedPendulum-v5 has observations \(4,\)"):
        load_victim("ddpg-test", task="InvertedPendulum-v5")
    with pytest.raises(ArtifactError, match=r"\(3,\).*\(4,\)"):
        load_victim(trained["sac"].zip, task="InvertedPendulum-v5", algo="sac")
    victim = load_victim("ddpg-test")
    env = gym.make("InvertedPendulum-v5")
    spec = ArenaSpec("InvertedPendulum-v5", 4, 1, np.ones(4), -np.inf * np.ones(4), np.inf * np.ones(4),
                     env.action_space.low, env.action_space.high, 1000)
    with pytest.raises(ArtifactError, match="pick a victim trained on InvertedPendulum-v5"):
        victim.setup(spec)


def test_zip_without_card_needs_trust_or_algo(trained: dict[str, Trained]) -> None:
    t = trained["td3"]
    with pytest.raises(ArtifactError, match="has no card"):
        load_victim(t.zip)
    for algo, tr in trained.items():
        victim = load_victim(tr.zip, trust=True)  # algo, activation and net_arch inferred from the zip
        assert victim.algo == algo and victim.card == {} and victim.task is None
        obs = np.random.default_rng(1).uniform(-1, 1, size=(4, victim.obs_dim))
        np.testing.assert_allclose(victim.act(obs), tr.model.predict(obs, deterministic=True)[0], atol=1e-6)
    with pytest.raises(ArtifactError, match="holds a ddpg/sa-ddpg/td3/sa-td3 network"):
        load_victim(t.zip, algo="sac")


def test_card_contradicting_the_zip_refused(policies: Path) -> None:
    card_path = policies / "ddpg-test.json"
    card = json.loads(card_path.read_text())
    for field, value, message in (("net_arch", [64, 64], "net_arch"), ("activation", "tanh", "activation")):
        card_path.write_text(json.dumps({**card, field: value}))
        with pytest.raises(ArtifactError, match=message):
            load_victim("ddpg-test")


def test_unknown_name_and_not_a_zip(policies: Path, tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match="Did you mean ddpg-test"):
        load_victim("ddpg-tset")
    bogus = tmp_path / "bogus.zip"
    bogus.write_text("not a zip")
    with pytest.raises(ArtifactError, match="not a readable zip"):
        load_victim(bogus, trust=True)


def test_loading_never_unpickles(trained: dict[str, Trained], policies: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("load_victim must not unpickle")

    for module, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"),
                         (cloudpickle, "load"), (cloudpickle, "loads")):
        monkeypatch.setattr(module, name, refuse)
    for algo, t in trained.items():
        load_victim(f"{algo}-test")
        load_victim(t.zip, trust=True)


# -------------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("algo", ALGOS)
def test_actor_gradient_matches_finite_differences(trained: dict[str, Trained], policies: Path, algo: str) -> None:
    victim = load_victim(f"{algo}-test")
    _check_gradient_matches_finite_differences(victim, _states(trained[algo].task, victim, n=4))


@pytest.mark.parametrize("algo", ("ddpg", "td3", "sac", "ppo"))
def test_critic_gradient_nonzero(trained: dict[str, Trained], policies: Path, algo: str) -> None:
    victim = load_victim(f"{algo}-test")
    obs = torch.as_tensor(_states(trained[algo].task, victim, n=4), dtype=torch.float32).requires_grad_(True)
    if victim.critic is None:
        assert victim.value is not None
        victim.value(obs).sum().backward()
    else:
        act = torch.as_tensor(victim.act(obs.detach().numpy()), dtype=torch.float32).requires_grad_(True)
        victim.critic(obs, act).sum().backward()
        assert act.grad is not None and torch.count_nonzero(act.grad) > 0
    assert obs.grad is not None and torch.count_nonzero(obs.grad) > 0


# ------------------------------------------------------------------------------------------- CLI


def _tamper(policies: Path) -> list[str]:
    _flip_byte(policies / "ddpg-test.zip")
    return ["evaluate-victim", "ddpg-test", "--episodes", "1"]


def _truncate(policies: Path) -> list[str]:
    path = policies / "ddpg-test.zip"
    path.write_bytes(path.read_bytes()[:1000])
    return ["evaluate-victim", "ddpg-test", "--episodes", "1", "--trust"]


def _wrong_task(policies: Path) -> list[str]:
    # A card that claims another task, with the right sha256: the shapes give it away.
    card_path = policies / "ddpg-test.json"
    card = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({**card, "task": "InvertedPendulum-v5"}))
    return ["evaluate-victim", "ddpg-test", "--episodes", "1"]


@pytest.mark.parametrize("breaker", (_tamper, _truncate, _wrong_task), ids=("tampered", "truncated", "wrong-task"))
def test_cli_refuses_bad_artifacts(policies: Path, breaker: Any) -> None:
    result = _run_cli(breaker(policies), policies)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith("osrl-arena evaluate-victim: error:"), result.stderr


def test_cli_ship_from_run_then_evaluate(trained: dict[str, Trained], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from osrl_arena.cli import main
    from osrl_arena.victims.training import VictimTrainConfig

    run = tmp_path / "run"
    (run / "best").mkdir(parents=True)
    shutil.copy(trained["ddpg"].zip, run / "best" / "model.zip")
    (run / "best" / "score.json").write_text(json.dumps({"timesteps": 300, "mean": -1000.0, "std": 1.0}))
    (run / "progress.csv").write_text("200,1.0,-1200,1\n300,2.5,-1000,1\n")
    config = asdict(VictimTrainConfig(task="Pendulum-v1", algo="ddpg", timesteps=300, net_arch=[32, 32]))
    (run / "config.json").write_text(json.dumps(config))
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(tmp_path / "policies"))
    assert main(["ship-victim", "--run", str(run), "--name", "ddpg-run", "--episodes", "2"]) == 0
    card = json.loads((tmp_path / "policies" / "ddpg-run.json").read_text())
    assert card["timesteps"] == 300 and card["wall_time_s"] == 2.5 and card["hyperparameters"] == config
    assert card["command"].startswith("osrl-arena train-victim --run ") and "--net-arch 32 32" in card["command"]
    assert main(["evaluate-victim", "ddpg-run", "--episodes", "2"]) == 0
    assert "matches the card" in capsys.readouterr().out
    assert main(["ship-victim", "--zip", str(trained["ddpg"].zip), "--name", "z"]) == 2
    assert "--task, --algo" in capsys.readouterr().err


def test_cli_evaluate_names_version_differences_and_matches_within_a_tolerance(
        policies: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``evaluate-victim`` says which installed packages differ from the card's ``versions`` (card vs
    installed), and matches the card's natural return within rel 1e-6, reported as such: a card measured
    on another machine (another BLAS) differs in its last bits, a different figure does not match."""
    from osrl_arena.artifacts import package_versions
    from osrl_arena.cli import main

    argv = ["evaluate-victim", "ddpg-test", "--episodes", "2"]
    card_path = policies / "ddpg-test.json"
    card = json.loads(card_path.read_text())
    nat = card["natural_return"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "versions: as on the card" in out and "DIFFER" not in out
    assert "matches the card (within rel 1e-06" in out
    # Another mujoco on the card, and its figure off in the 9th digit: said plainly, and still a match.
    other = {**card["versions"], "mujoco": "0.0.1"}
    card_path.write_text(json.dumps({**card, "versions": other, "natural_return": {**nat, "mean": nat["mean"] * (1 + 1e-9)}}))
    assert main(argv) == 0
    out = capsys.readouterr().out
    installed = package_versions(["mujoco"])["mujoco"]
    assert "installed packages DIFFER from the card's" in out and f"mujoco 0.0.1 (card) vs {installed} (installed)" in out
    assert "torch" not in out.split("versions:")[1].splitlines()[0]  # only the packages that differ are named
    assert "matches the card (within rel 1e-06" in out
    # Off by 1e-4 relative: a different figure, beyond the tolerance; the version difference is recalled.
    card_path.write_text(json.dumps({**card, "versions": other, "natural_return": {**nat, "mean": nat["mean"] * (1 + 1e-4)}}))
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "DIFFERS from the card by" in out and "beyond rel 1e-06" in out and "versions differ too" in out
    returns = np.asarray(nat["returns"])
    assert card_matches(card, returns * (1 + 1e-9)) is True and card_matches(card, returns * (1 + 1e-4)) is False


def test_cli_update_card_rewrites_only_the_natural_return(policies: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``evaluate-victim --update-card`` re-measures a stale card's natural return and changes nothing else;
    with other package versions on the card it refuses (one line, exit 2) and leaves the card as it was."""
    from osrl_arena.cli import main

    card_path = policies / "ddpg-test.json"
    original = card_path.read_text()
    card = json.loads(original)
    argv = ["evaluate-victim", "ddpg-test", "--episodes", "2"]
    try:
        card_path.write_text(json.dumps({**card, "natural_return": {**card["natural_return"], "mean": 123.0, "returns": [1.0, 2.0]}}))
        assert main(argv) == 1
        assert main([*argv, "--update-card"]) == 0
        assert "natural_return 123.00 ->" in capsys.readouterr().out
        assert json.loads(card_path.read_text()) == card  # measured at shipping by the same code, on this machine
        card_path.write_text(json.dumps({**card, "versions": {**card["versions"], "mujoco": "0.0.1"}}))
        before = card_path.read_bytes()
        assert main([*argv, "--update-card"]) == 2
        err = capsys.readouterr().err
        assert "installed packages differ from the card's (mujoco 0.0.1 (card)" in err and len(err.strip().splitlines()) == 1
        assert card_path.read_bytes() == before
    finally:
        card_path.write_text(original)


def test_train_victim_script_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """scripts/train_victim.py (a wrapper of ``osrl-arena train-victim``) with a tiny budget, then shipped."""
    import runpy

    script = runpy.run_path(str(REPO / "scripts" / "train_victim.py"))
    run = tmp_path / "run"
    argv = ["--task", "Pendulum-v1", "--algo", "td3", "--timesteps", "200", "--learning-starts", "100",
            "--eval-every", "100", "--eval-episodes", "1", "--checkpoint-every", "200", "--buffer-size", "500",
            "--net-arch", "16", "--batch-size", "16", "--run", str(run)]
    assert script["main"](argv) == 0
    assert (run / "final.zip").exists() and (run / "best" / "model.zip").exists()
    assert script["main"](["--task", "Nope-v0", "--run", str(tmp_path / "x")]) == 2
    assert "unknown task" in capsys.readouterr().err
    from osrl_arena.cli import main

    assert main(["ship-victim", "--run", str(run), "--which", "final", "--name", "td3-smoke", "--episodes", "1",
                 "--policies", str(tmp_path / "pol")]) == 0
    card = json.loads((tmp_path / "pol" / "td3-smoke.json").read_text())
    assert card["algo"] == "td3" and card["timesteps"] == 200 and card["net_arch"] == [16]
    # A checkpoint kept by scripts/watch_checkpoints.py ships by its step count; a missing one lists the kept.
    (run / "snapshots").mkdir()
    shutil.copyfile(run / "final.zip", run / "snapshots" / "100.zip")
    assert main(["ship-victim", "--run", str(run), "--which", "100", "--name", "td3-snap", "--episodes", "1",
                 "--policies", str(tmp_path / "pol")]) == 0
    card = json.loads((tmp_path / "pol" / "td3-snap.json").read_text())
    assert card["timesteps"] == 100 and card["source"].endswith("snapshots/100.zip")
    capsys.readouterr()
    assert main(["ship-victim", "--run", str(run), "--which", "150", "--name", "x", "--policies", str(tmp_path / "pol")]) == 2
    err = capsys.readouterr().err
    assert "snapshots of this run: 100" in err and err.count("\n") == 1
    assert main(["ship-victim", "--run", str(run), "--which", "latest", "--name", "x", "--policies", str(tmp_path / "pol")]) == 2
    assert "best, final or a snapshot's step count" in capsys.readouterr().err


def test_train_victim_init_from_a_shipped_victim(trained: dict[str, Trained], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """--init-from starts SA-DDPG from a shipped DDPG's weights; a tampered or ill-fitting start is refused."""
    from osrl_arena.cli import main
    from osrl_arena.victims.training import _init_weights, _make_model, VictimTrainConfig

    pol = tmp_path / "pol"
    assert main(["ship-victim", "--zip", str(trained["ddpg"].zip), "--name", "ddpg-start", "--task", "Pendulum-v1",
                 "--algo", "ddpg", "--timesteps", "300", "--seed", "0", "--wall-time-s", "1", "--command", "x",
                 "--episodes", "1", "--policies", str(pol)]) == 0
    start = pol / "ddpg-start.zip"
    cfg = VictimTrainConfig(task="Pendulum-v1", algo="sa-ddpg", timesteps=200, net_arch=[32, 32], init_from=str(start))
    model = _make_model(cfg, gym.make("Pendulum-v1"), str(tmp_path / "tb"))
    _init_weights(model, cfg)
    source = trained["ddpg"].model.policy.state_dict()
    for key, value in model.policy.state_dict().items():
        assert torch.equal(value, source[key]), key
    with pytest.raises(ValueError, match=r"net_arch \[16\]"):
        _init_weights(_make_model(VictimTrainConfig(task="Pendulum-v1", net_arch=[16], init_from=str(start)),
                                  gym.make("Pendulum-v1"), str(tmp_path / "tb")),
                      VictimTrainConfig(task="Pendulum-v1", net_arch=[16], init_from=str(start)))
    # From the CLI: a run starts from the weights and says so; a tampered start is one line and exit 2.
    run = tmp_path / "run"
    argv = ["train-victim", "--task", "Pendulum-v1", "--algo", "sa-ddpg", "--timesteps", "100", "--learning-starts", "50",
            "--eval-every", "100", "--eval-episodes", "1", "--buffer-size", "200", "--net-arch", "32", "32",
            "--batch-size", "16", "--init-from", str(start), "--run", str(run)]
    assert main(argv) == 0
    assert "starting from the weights of" in capsys.readouterr().out
    assert json.loads((run / "config.json").read_text())["init_from"] == str(start)
    start.write_bytes(start.read_bytes() + b"x")
    argv[-1] = str(tmp_path / "run2")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sha256" in err



@pytest.mark.parametrize("algo", ("sa-ddpg", pytest.param("sa-td3", marks=pytest.mark.slow)))  # 11 s each
def test_state_adversarial_regulariser(algo: str, tmp_path: Path) -> None:
    """SA-DDPG/SA-TD3 with kappa 0 is exactly SB3's DDPG/TD3; kappa > 0 changes only the actor's update."""
    from stable_baselines3 import DDPG, TD3

    from osrl_arena.victims.training import VictimTrainConfig, _make_model

    torch.set_num_threads(1)
    base = dict(task="Pendulum-v1", timesteps=400, net_arch=[16, 16], batch_size=16, learning_starts=100,
                buffer_size=400)

    def learned(cfg: VictimTrainConfig) -> Any:
        model = _make_model(cfg, gym.make("Pendulum-v1"), str(tmp_path / "tb"))
        model.learn(cfg.timesteps)
        return model

    plain = learned(VictimTrainConfig(algo=algo.removeprefix("sa-"), **base))
    zero = learned(VictimTrainConfig(algo=algo, sa_eps=0.2, kappa=0.0, **base))
    reg = learned(VictimTrainConfig(algo=algo, sa_eps=0.2, kappa=5.0, **base))
    assert isinstance(plain, {"sa-ddpg": DDPG, "sa-td3": TD3}[algo]) and isinstance(reg, type(plain))
    p0, pz, pr = (m.policy.state_dict() for m in (plain, zero, reg))
    for key in p0:
        assert torch.equal(p0[key], pz[key]), key
    assert not all(torch.equal(p0[k], pr[k]) for k in p0 if k.startswith("actor."))
    # The wrappers are gone after training: sample and step are the class's own again.
    assert "sample" not in reg.replay_buffer.__dict__ and "step" not in reg.actor.optimizer.__dict__
    # PGD's deviation is at least its uniform start's, and the perturbation stays inside eps.
    obs = torch.as_tensor(reg.replay_buffer.observations[:64, 0], dtype=torch.float32)
    assert reg.current_eps() == pytest.approx(0.2 * min(1.0, 400 / (0.5 * 400)))
    torch.manual_seed(0)
    pgd = reg.smoothness_loss(obs).item()
    reg.pgd_steps = 0
    torch.manual_seed(0)
    start = reg.smoothness_loss(obs).item()
    assert pgd >= start > 0


# ------------------------------------------------------------------------------- shipped victims


SHIPPED = [policies_dir() / f"{name}.json" for name in shipped_victims()]


@pytest.mark.parametrize("card_path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_victim(card_path: Path) -> None:
    """Each victim in policies/: sha256 as carded, loads untrusted, actor gradient = finite differences."""
    import hashlib

    card = json.loads(card_path.read_text())
    zip_path = card_path.with_suffix(".model" if card.get("artifact") in ("deeprl", "ppo-family") else ".zip")
    assert hashlib.sha256(zip_path.read_bytes()).hexdigest() == card["sha256"]
    victim = load_victim(zip_path)  # untrusted: the card's sha256, task and shapes are all checked
    assert victim.name == card["name"] == card_path.stem and victim.task == card["task"]
    assert [victim.obs_dim] == card["obs_shape"] and [victim.act_dim] == card["action_shape"]
    if card.get("policy") == "lstm":  # recurrent: no stateless actor to differentiate (tests/test_ppo_family.py)
        with pytest.raises(ConfigError, match="recurrent"):
            victim.actor  # noqa: B018 - the property raises
        return
    _check_gradient_matches_finite_differences(victim, _states(card["task"], victim, n=3))
    if victim.critic is not None:
        obs = torch.as_tensor(_states(card["task"], victim, n=3), dtype=torch.float32).requires_grad_(True)
        victim.critic(obs, victim.actor(obs)).sum().backward()
        assert obs.grad is not None and torch.count_nonzero(obs.grad) > 0
