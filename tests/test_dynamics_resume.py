"""train-dynamics checkpoints every stage (tensors + JSON, no pickles) and resumes bit for bit when re-run."""

from __future__ import annotations

import dataclasses
import fractions
import json

import numpy as np
import pytest
import torch

from osrl_arena.cli.dynamics import TrainDynamicsConfig, train_dynamics
from osrl_arena.dynamics import training
from osrl_arena.dynamics.artifact import load_dynamics
from osrl_arena.errors import ArtifactError, ConfigError

TASK = "InvertedPendulum-v5"


def _cfg(tmp_path, name: str) -> TrainDynamicsConfig:
    # A tiny run of every neural kind: a few short episodes, small networks, a few epochs.
    return TrainDynamicsConfig(victim=f"random-{TASK}", kind="all", episodes=6, seed=2, out=str(tmp_path / name),
                               max_epochs=4, patience=2, hidden=(8, 8), members=2, horizon=3,
                               calibration_episodes=2, detection_episodes=1, max_episode_steps=25,
                               run_dir=str(tmp_path / name / "run"), command="test")


class Killed(BaseException):
    """Stands for a SIGKILL: nothing after it runs (not an Exception, so no handler catches it)."""


def _saves(monkeypatch, kill_at: int | None) -> list[tuple[str, str]]:
    """Log the fit's checkpoint writes (kind, phase); "kill" the process just before write number ``kill_at``."""
    calls: list[tuple[str, str]] = []
    real = training.save_tensor_file

    def save(path, obj):
        calls.append((path.parent.name, obj["phase"]))
        if len(calls) == kill_at:
            path.with_name(f".{path.name}.tmp").write_bytes(b"half a file")  # killed while writing
            raise Killed
        real(path, obj)

    monkeypatch.setattr(training, "save_tensor_file", save)
    return calls


def _artifacts(folder) -> dict[str, tuple[dict, dict]]:
    out = {}
    for card_path in sorted(folder.glob("dyn-*.json")):
        model, card = load_dynamics(card_path)
        card.pop("command")
        card["config"].pop("out")  # the two runs write to two folders
        card["fit"].pop("seconds")
        card["fit"].pop("resumed", None)
        out[card_path.stem] = (model.state_dict(), card)
    return out


def test_a_killed_train_dynamics_resumes_to_the_same_artifacts_bit_for_bit(tmp_path, monkeypatch):
    ref_cfg = _cfg(tmp_path, "ref")
    calls = _saves(monkeypatch, None)
    train_dynamics(ref_cfg, log=lambda *_: None)
    # One write per epoch; the fits (segments): mlp, ensemble, multistep's 1-step pre-training and its fine-tuning.
    segments = list(dict.fromkeys(calls))
    assert segments == [("mlp", "one_step"), ("ensemble", "one_step"), ("multistep", "one_step"),
                        ("multistep", "multistep")], segments
    ref = _artifacts(tmp_path / "ref")
    # Linear, the three neural kinds and the simulator (kind "sim": no fit, so no checkpoint of its own).
    assert sorted(stem.rsplit("-", 1)[1] for stem in ref) == ["ensemble", "linear", "mlp", "multistep", "sim"], sorted(ref)

    cfg = _cfg(tmp_path, "killed")
    # A kill at a seeded random epoch inside each fit (never its last: something is left to do), each re-run
    # resuming from the checkpoint the one before it left.
    rng = np.random.default_rng(31)
    done = 0
    for seg in segments:
        writes = [i + 1 for i, c in enumerate(calls) if c == seg]
        kill_at = int(rng.integers(writes[0], writes[-1]))  # in [first, last)
        _saves(monkeypatch, kill_at - done)
        with pytest.raises(Killed):
            train_dynamics(cfg, log=lambda *_: None)
        done = kill_at - 1  # the writes before the kill are on disk
    lines = []
    _saves(monkeypatch, None)
    train_dynamics(cfg, log=lines.append)
    assert lines[0].startswith("read "), lines  # the collected data came from the checkpoint
    got = _artifacts(tmp_path / "killed")
    assert got.keys() == ref.keys()
    for stem, (tensors, card) in ref.items():
        assert tensors.keys() == got[stem][0].keys()
        for name, t in tensors.items():
            assert torch.equal(t, got[stem][0][name]), f"{stem}: {name} differs after the resume"
        assert got[stem][1] == card, stem
    # A run that is done does nothing again.
    lines.clear()
    train_dynamics(cfg, log=lines.append)
    assert sum("done in an earlier run" in line for line in lines) == len(ref), lines


def test_the_checkpoints_hold_no_pickles_and_another_config_is_refused(tmp_path):
    cfg = dataclasses.replace(_cfg(tmp_path, "one"), kind="mlp")
    train_dynamics(cfg, log=lambda *_: None)
    ck = tmp_path / "one" / "run" / "checkpoint"
    state = torch.load(ck / "mlp" / "fit.pt", weights_only=True)  # tensors and plain containers only
    assert state["format"] == training.FIT_FORMAT and state["phase"] == "one_step"
    with np.load(ck / "data.npz", allow_pickle=False) as z:
        assert z["source"].dtype.kind == "U"
    assert json.loads((ck / "mlp" / "calibration.json").read_text())["episodes"] == 2
    with pytest.raises(ConfigError, match=r"other settings \(max_epochs: 4 -> 5\); pass another --run folder"):
        train_dynamics(dataclasses.replace(cfg, max_epochs=5), log=lambda *_: None)
    (ck / "mlp" / "done.json").unlink()
    torch.save({"format": training.FIT_FORMAT, "evil": fractions.Fraction(1, 3)}, ck / "mlp" / "fit.pt")
    with pytest.raises(ArtifactError, match=r"fit\.pt holds pickled Python objects.*delete .*fit\.pt to fit this"):
        train_dynamics(cfg, log=lambda *_: None)
