"""Training checkpoints resume through tensors, ``.npz`` arrays and JSON only (osrl_arena.checkpoints).

A crafted pickle payload at any path the resume reads (the state file, the replay file, an old-format
``model.zip`` or ``replay.pkl``) never runs: the run refuses in one line. A resume restores the learner
exactly: continued side by side with the model it was saved from (both reseeded, both on fresh episodes), it
gives bit-identical weights.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from osrl_arena import checkpoints
from osrl_arena.cli import main
from osrl_arena.errors import ArenaError
from osrl_arena.victims import policies_dir
from osrl_arena.victims.training import VictimTrainConfig, _make_model, _resume_model, train_victim


class Payload:
    """Unpickling this writes ``marker``: the proof that a loader ran pickled code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return a == b


TINY = dict(task="Pendulum-v1", learning_starts=50, eval_every=1000, eval_episodes=1, checkpoint_every=100,
            buffer_size=1000, net_arch=[16], batch_size=16)
TINY_ARGV = ["--task", "Pendulum-v1", "--algo", "td3", "--learning-starts", "50", "--eval-every", "1000",
             "--eval-episodes", "1", "--checkpoint-every", "100", "--buffer-size", "1000", "--net-arch", "16",
             "--batch-size", "16"]


def test_the_payload_is_live(tmp_path: Path) -> None:
    """The payload the other tests plant does run when unpickled (so its absence there means something)."""
    pickle.loads(pickle.dumps(Payload(tmp_path / "pwned")))
    assert (tmp_path / "pwned").read_text() == "pwned"


@pytest.mark.parametrize("algo", ["td3", "sac", "sa-ddpg"])
def test_a_restored_learner_continues_as_the_one_it_was_saved_from(algo: str, tmp_path: Path) -> None:
    """Weights, Adam moments, SAC's entropy coefficient, the replay buffer, the counters, SA-DDPG's feature stds."""
    kw = {**TINY, "sa_eps_unit": "std"} if algo == "sa-ddpg" else TINY
    cfg = VictimTrainConfig(algo=algo, timesteps=300, **kw)
    tb = str(tmp_path / "tb")
    original = _make_model(cfg, gym.make(cfg.task), tb)
    original.learn(150)
    ck = tmp_path / "checkpoint"
    ck.mkdir()
    extra = {"obs_std": original._obs_std} if algo == "sa-ddpg" else {}
    checkpoints.save_state(original, checkpoints.state_path(ck, 150), extra)
    checkpoints.save_replay(original.replay_buffer, checkpoints.replay_path(ck, 150))
    (ck / "meta.json").write_text(json.dumps({"format": checkpoints.FORMAT, "timesteps": 150, "wall_s": 1.0}))

    restored = _resume_model(cfg, ck, checkpoints.find_checkpoint(ck, "x"), gym.make(cfg.task), tb)
    assert _same(restored.get_parameters(), original.get_parameters())
    assert (restored.num_timesteps, restored._n_updates, restored._episode_num) == (
        original.num_timesteps, original._n_updates, original._episode_num)
    buf, ref = restored.replay_buffer, original.replay_buffer
    assert (buf.pos, buf.full, buf.buffer_size) == (ref.pos, ref.full, ref.buffer_size) == (150, False, 300)
    for name in checkpoints.REPLAY_ARRAYS:
        assert np.array_equal(getattr(buf, name), getattr(ref, name)), name
    # What a resume does not restore: the episode in progress and the random streams. With both reset
    # alike (torch's and numpy's global streams are shared: reseeded just before each learns), the two
    # learners continue to the same bits.
    original._last_obs = None
    for model in (original, restored):
        model.set_random_seed(cfg.seed + 150)  # as _resume_model does
        model.learn(100, reset_num_timesteps=False)
    assert _same(restored.get_parameters(), original.get_parameters())
    if algo == "sac":
        assert torch.equal(restored.log_ent_coef, original.log_ent_coef)


def test_train_victim_resumes_from_its_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Stopped at a checkpoint, resumed (twice, from copies): same steps as uninterrupted, same bits twice."""
    cfg = dict(algo="td3", **TINY)
    train_victim(VictimTrainConfig(timesteps=200, **cfg), tmp_path / "a")
    ck = tmp_path / "a" / "checkpoint"
    assert sorted(p.name for p in ck.iterdir()) == ["meta.json", "model.zip", "replay-200.npz", "state-200.pt"]
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    capsys.readouterr()
    for run in ("a", "b"):
        train_victim(VictimTrainConfig(timesteps=300, **cfg), tmp_path / run)
    assert capsys.readouterr().out.count("at 200 steps") == 2
    train_victim(VictimTrainConfig(timesteps=300, **cfg), tmp_path / "whole")
    states = {run: checkpoints.load_state(checkpoints.state_path(tmp_path / run / "checkpoint", 300), "x")
              for run in ("a", "b", "whole")}
    assert all(s["num_timesteps"] == 300 for s in states.values())
    assert states["a"]["n_updates"] == states["whole"]["n_updates"] == 250
    assert _same(states["a"], states["b"])  # a resume is deterministic
    # ... but not the uninterrupted run's bits: the episode in progress at step 200 is not restored.
    assert not _same(states["a"]["params"]["policy"], states["whole"]["params"]["policy"])
    assert sorted(p.name for p in ck.iterdir()) == ["meta.json", "model.zip", "replay-300.npz", "state-300.pt"]


@pytest.fixture(scope="module")
def victim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("victim") / "run"
    assert main(["train-victim", *TINY_ARGV, "--timesteps", "100", "--run", str(run)]) == 0
    return run


def _plant(run: Path, tmp_path: Path, name: str) -> tuple[Path, Path]:
    """A copy of ``run`` and a marker path; ``name``'s file in its checkpoint holds the payload."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    marker = tmp_path / "pwned"
    target = copy / "checkpoint" / name
    if name.endswith(".pt"):
        torch.save({"format": checkpoints.FORMAT, "params": Payload(marker)}, target)
    elif name.endswith(".npz"):
        good = dict(np.load(target, allow_pickle=False))
        np.savez(target, **{**good, "observations": np.array([Payload(marker)], dtype=object)})
    return copy, marker


@pytest.mark.parametrize("name", ["state-100.pt", "replay-100.npz"])
def test_a_payload_in_a_checkpoint_file_never_runs(name: str, victim_run: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    run, marker = _plant(victim_run, tmp_path, name)
    capsys.readouterr()
    assert main(["train-victim", *TINY_ARGV, "--timesteps", "200", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert name in err and err.count("\n") == 1
    assert not marker.exists()


def _legacy(run: Path, marker: Path, algo: str = "td3") -> None:
    """``run/checkpoint`` as the old format wrote it, each pickle carrying the payload."""
    from stable_baselines3 import PPO, TD3

    ck = run / "checkpoint"
    shutil.rmtree(ck, ignore_errors=True)
    ck.mkdir(parents=True)
    model = TD3("MlpPolicy", "Pendulum-v1", device="cpu") if algo == "td3" else PPO("MlpPolicy", "Pendulum-v1", device="cpu")
    model.payload = Payload(marker)  # SB3 cloudpickles it into the zip's data; its own load would run it
    model.save(ck / "model.zip")
    (ck / "replay.pkl").write_bytes(pickle.dumps(Payload(marker)))
    (ck / "meta.json").write_text(json.dumps({"timesteps": 100, "wall_s": 1.0}))


def test_an_old_pickle_based_victim_checkpoint_is_refused(victim_run: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    run, marker = _plant(victim_run, tmp_path, "")
    _legacy(run, marker)
    before = sorted(p.name for p in (run / "checkpoint").iterdir())
    capsys.readouterr()
    assert main(["train-victim", *TINY_ARGV, "--timesteps", "200", "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "old pickle-based checkpoint (model.zip, replay.pkl), which is never resumed" in err
    assert "delete" in err and "from step 0" in err and err.count("\n") == 1
    assert not marker.exists()
    assert sorted(p.name for p in (run / "checkpoint").iterdir()) == before  # nothing of the user's is lost
    # As the message says: without the checkpoint, the run trains again from step 0.
    shutil.rmtree(run / "checkpoint")
    assert main(["train-victim", *TINY_ARGV, "--timesteps", "100", "--run", str(run)]) == 0
    assert "resuming" not in capsys.readouterr().out and not marker.exists()


ATTACKER_VICTIM = "ddpg-invertedpendulum"
ATTACKER_ARGV = ["--victim", ATTACKER_VICTIM, "--eps", "0.3", "--n-envs", "1", "--vec-env", "dummy", "--n-steps",
                 "64", "--batch-size", "64", "--n-epochs", "2", "--net-arch", "16", "--max-episode-steps", "50",
                 "--eval-every", "64", "--checkpoint-every", "64", "--eval-episodes", "1"]
needs_victim = pytest.mark.skipif(not (policies_dir() / f"{ATTACKER_VICTIM}.zip").exists(),
                                  reason=f"{ATTACKER_VICTIM} is not shipped")


@needs_victim
def test_train_attacker_resume_and_payloads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Resumes deterministically from its tensors; a payload in the state file or an old model.zip never runs."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["train-attacker", "--run", str(a), "--timesteps", "128", *ATTACKER_ARGV]) == 0
    meta = json.loads((a / "checkpoint" / "meta.json").read_text())
    assert meta["format"] == checkpoints.FORMAT and meta["timesteps"] == 128
    assert sorted(p.name for p in (a / "checkpoint").iterdir()) == ["meta.json", "state-128.pt"]
    shutil.copytree(a, b)
    capsys.readouterr()
    for run in (a, b):
        assert main(["train-attacker", "--run", str(run), "--timesteps", "192", *ATTACKER_ARGV]) == 0
    assert capsys.readouterr().out.count("at 128 steps") == 2
    states = [checkpoints.load_state(checkpoints.state_path(r / "checkpoint", 192), "x") for r in (a, b)]
    assert states[0]["num_timesteps"] == 192 and _same(states[0], states[1])

    marker = tmp_path / "pwned"
    torch.save({"format": checkpoints.FORMAT, "params": Payload(marker)}, checkpoints.state_path(a / "checkpoint", 192))
    assert main(["train-attacker", "--run", str(a), "--timesteps", "256", *ATTACKER_ARGV]) == 2
    err = capsys.readouterr().err
    assert "state-192.pt" in err and err.count("\n") == 1 and not marker.exists()

    _legacy(b, marker, algo="ppo")
    assert main(["train-attacker", "--run", str(b), "--timesteps", "256", *ATTACKER_ARGV]) == 2
    err = capsys.readouterr().err
    assert "old pickle-based checkpoint" in err and err.count("\n") == 1 and not marker.exists()


def test_find_checkpoint_ignores_a_first_checkpoint_killed_before_its_meta(tmp_path: Path) -> None:
    ck = tmp_path / "checkpoint"
    ck.mkdir()
    assert checkpoints.find_checkpoint(ck, "x") is None
    (ck / "state-100.pt").write_bytes(b"half")
    (ck / "model.zip").write_bytes(b"zip")
    assert checkpoints.find_checkpoint(ck, "x") is None  # nothing complete: the run starts at step 0
    (ck / "meta.json").write_text(json.dumps({"format": checkpoints.FORMAT, "timesteps": 200, "wall_s": 1.0}))
    with pytest.raises(ArenaError, match="state-200.pt, which is missing"):
        checkpoints.find_checkpoint(ck, "x")
