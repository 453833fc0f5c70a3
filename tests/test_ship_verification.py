"""The ship-time check against SB3's own policy class fails when it should: a zip whose rebuilt policy does not
act as SB3's policy holding the zip's tensors is refused, and nothing is shipped.

The rebuilt policy is made to disagree with the zip's tensors by perturbing one weight of the actor
:func:`osrl_arena.victims.sb3.build_policy` returns (as a wrong rebuild would); SB3's reference policy still
holds the zip's own tensors. Each test first ships the same zip unperturbed, so the check is seen to pass there.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from osrl_arena.errors import ArtifactError
from osrl_arena.victims import policies_dir, sb3

VICTIM = "ddpg-invertedpendulum"
ATTACKER = "attacker-ddpg-invertedpendulum-eps0.03"


def _disagreeing(monkeypatch) -> None:
    """Make every rebuilt actor differ from its zip's tensors: its first layer's weight moved by 0.05."""
    real = sb3.build_policy

    def rebuilt_wrong(*args, **kwargs):
        built = real(*args, **kwargs)
        actor = copy.deepcopy(built.actor)
        first = next(m for m in actor.net if isinstance(m, torch.nn.Linear))
        with torch.no_grad():
            first.weight += 0.05
        return dataclasses.replace(built, actor=actor)

    monkeypatch.setattr(sb3, "build_policy", rebuilt_wrong)


def test_ship_victim_refuses_a_zip_whose_rebuilt_actor_disagrees_with_sb3(tmp_path, monkeypatch):
    src = tmp_path / "model.zip"
    shutil.copyfile(policies_dir() / f"{VICTIM}.zip", src)
    args = (src, "v", "InvertedPendulum-v5", "ddpg", "test", {}, 0, 0, 0.0)
    assert sb3.ship_victim(*args, episodes=1, policies=tmp_path / "ok").is_file()  # the check passes as shipped
    _disagreeing(monkeypatch)
    out = tmp_path / "refused"
    with pytest.raises(ArtifactError, match=r"the rebuilt actor differs from SB3's predict by up to \S+; the card's"):
        sb3.ship_victim(*args, episodes=1, policies=out)
    assert not (out / "v.zip").exists() and not (out / "v.json").exists()


def _run_of(name: str, folder: Path) -> Path:
    """A train-attacker run folder holding a shipped attacker as its final model (episodes cut to 30 steps)."""
    card = json.loads((policies_dir() / f"{name}.json").read_text())
    run = folder / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({**card["hyperparameters"], "max_episode_steps": 30}))
    shutil.copyfile(policies_dir() / f"{name}.zip", run / "final.zip")
    (run / "final.json").write_text(json.dumps({"timesteps": card["timesteps"], "wall_s": 1.0}))
    return run


def test_ship_attacker_refuses_a_zip_whose_rebuilt_policy_disagrees_with_sb3(tmp_path, monkeypatch):
    from osrl_arena.attacks.training import ship_role

    run = _run_of(ATTACKER, tmp_path)
    assert ship_role(run, "a", episodes=1, policies=tmp_path / "ok").is_file()  # the check passes as shipped
    _disagreeing(monkeypatch)
    out = tmp_path / "refused"
    with pytest.raises(ArtifactError, match=r"the rebuilt attacker differs from SB3's predict by up to"):
        ship_role(run, "a", episodes=1, policies=out)
    assert not (out / "a.zip").exists() and not (out / "a.json").exists()
