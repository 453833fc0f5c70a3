"""Hostile and malformed inputs (issue 15, "Results you can trust"): each refused with one line, never a
traceback, a MemoryError, a three-line torch message or unpickled code."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import sqlite3
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from osrl_arena.artifacts import load_tensors
from osrl_arena.cli import build_parser, main
from osrl_arena.errors import ArenaActionError, ArenaError, ArtifactError
from osrl_arena.victims import sb3

REPO_POLICIES = Path(__file__).resolve().parents[1] / "policies"
VICTIM = "ddpg-invertedpendulum"  # a small shipped victim (1 MB zip)
TASK = "InvertedPendulum-v5"
MiB = 1 << 20


def _one_line(err: BaseException) -> str:
    text = str(err)
    assert "\n" not in text and "\x1b" not in text, text
    return text


# ----------------------------------------------------------------------------------------------------------
# 1. Zip readers read only the entries they use, and cap their sizes


def _write_zeros(archive: zipfile.ZipFile, name: str, size: int) -> None:
    """A deflated entry of ``size`` zero bytes, written in chunks (16 MiB of memory, whatever ``size``)."""
    chunk = bytes(16 * MiB)
    with archive.open(name, "w", force_zip64=True) as out:
        left = size
        while left:
            n = min(left, len(chunk))
            out.write(chunk[:n] if n < len(chunk) else chunk)
            left -= n


def _copy_victim(folder: Path) -> Path:
    dst = folder / f"{VICTIM}.zip"
    shutil.copy(REPO_POLICIES / f"{VICTIM}.zip", dst)
    shutil.copy(REPO_POLICIES / f"{VICTIM}.json", dst.with_suffix(".json"))
    return dst


@pytest.fixture(scope="module")
def junk_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped victim's zip plus an unused 1.5 GiB entry of zeros (about 7 MB compressed)."""
    path = _copy_victim(tmp_path_factory.mktemp("junk"))
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        _write_zeros(archive, "junk.bin", 1536 * MiB)
    assert zipfile.ZipFile(path).getinfo("junk.bin").file_size == 1536 * MiB
    return path


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the zip entries opened for reading (ZipFile.read goes through ZipFile.open)."""
    names: list[str] = []
    real = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if mode == "r":
            names.append(name.filename if isinstance(name, zipfile.ZipInfo) else str(name))
        return real(self, name, mode, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    return names


def test_unused_huge_entry_is_never_read(junk_zip: Path, opened: list[str]) -> None:
    victim = sb3.load_victim(junk_zip, trust=True)  # trusted: the junk changed the zip's sha256
    assert "junk.bin" not in opened and {"data", "policy.pth"} <= set(opened)
    reference = sb3.load_victim(VICTIM)
    obs = np.random.default_rng(0).normal(size=(5, 4))
    np.testing.assert_array_equal(victim.act(obs), reference.act(obs))


def test_slimming_drops_an_unused_huge_entry_unread(junk_zip: Path, opened: list[str]) -> None:
    slim = sb3.slim_zip(sb3.read_artifact(junk_zip))  # what ship-victim / ship-attacker write
    assert "junk.bin" not in opened
    names = zipfile.ZipFile(io.BytesIO(slim)).namelist()
    assert "junk.bin" not in names and {"data", "policy.pth", "actor.optimizer.pth"} <= set(names)


def test_used_entry_over_the_cap_refused_before_reading(tmp_path: Path, opened: list[str]) -> None:
    src = zipfile.ZipFile(REPO_POLICIES / f"{VICTIM}.zip")
    big = tmp_path / "big.zip"
    size = sb3.MAX_WEIGHTS_ENTRY_BYTES + MiB
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for info in src.infolist():
            if info.filename == "policy.pth":
                _write_zeros(archive, "policy.pth", size)
            else:
                archive.writestr(info.filename, src.read(info.filename))
    opened.clear()
    with pytest.raises(ArtifactError) as err:
        sb3.load_victim(big, task=TASK, algo="ddpg")
    text = _one_line(err.value)
    assert "'policy.pth'" in text and str(size) in text and str(sb3.MAX_WEIGHTS_ENTRY_BYTES) in text
    assert "policy.pth" not in opened


@pytest.mark.parametrize(
    "cap, entry",
    [("MAX_TEXT_ENTRY_BYTES", "'data'"), ("MAX_READ_BYTES", "in all"), ("MAX_ZIP_FILE_BYTES", "model zip"),
     ("MAX_ZIP_ENTRIES", "declares 7 zip entries")],
)
def test_each_cap_is_enforced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cap: str, entry: str) -> None:
    path = _copy_victim(tmp_path)
    limit = 3 if cap == "MAX_ZIP_ENTRIES" else 1000
    monkeypatch.setattr(sb3, cap, limit)
    with pytest.raises(ArtifactError, match="cap") as err:
        sb3.load_victim(path)
    assert entry in _one_line(err.value) and f"cap of {limit}" in str(err.value)


def test_torch_artifact_files_over_the_cap_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import osrl_arena.artifacts as artifacts
    from osrl_arena.dynamics.artifact import load_dynamics

    monkeypatch.setattr(artifacts, "MAX_ARTIFACT_BYTES", 1000)
    with pytest.raises(ArtifactError, match="over the cap of 1000 bytes for a dynamics model") as err:
        load_dynamics(REPO_POLICIES / "dyn-ddpg-invertedpendulum-mlp")
    _one_line(err.value)
    with pytest.raises(ArtifactError, match="over the cap of 1000 bytes for a DeepRL state dict"):
        sb3.load_victim("zhang2020-ddpg-hopper")


# ----------------------------------------------------------------------------------------------------------
# 2. A pickled payload in a torch file: one line, and nothing unpickled


class _Payload:
    """Unpickling it would create the file ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> Any:
        return (open, (str(self.marker), "w"))


def _payload_blob(marker: Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"weight": torch.zeros(2), "payload": _Payload(marker)}, buf)
    return buf.getvalue()


def _check_pickle_refusal(err: BaseException, marker: Path) -> None:
    text = _one_line(err)
    assert "pickled Python objects" in text and "never unpickles" in text, text
    assert "weights_only=False" not in text  # torch's advice to unpickle is not passed on
    assert not marker.exists()


def test_load_tensors_refuses_pickled_objects_in_one_line(tmp_path: Path) -> None:
    marker = tmp_path / "MARKER"
    with pytest.raises(ArtifactError) as err:
        load_tensors(_payload_blob(marker), "x.pt", "re-save it with torch.save(state_dict)")
    _check_pickle_refusal(err.value, marker)
    assert str(err.value).startswith("x.pt holds pickled Python objects")


def test_dynamics_pt_with_pickled_objects_refused_in_one_line(tmp_path: Path) -> None:
    from osrl_arena.dynamics.artifact import load_dynamics

    marker = tmp_path / "MARKER"
    stem = tmp_path / "dyn-x-linear"
    blob = _payload_blob(marker)
    stem.with_suffix(".pt").write_bytes(blob)
    card = json.loads((REPO_POLICIES / "dyn-ddpg-invertedpendulum-linear.json").read_text())
    card.update(weights_file=stem.with_suffix(".pt").name, sha256=hashlib.sha256(blob).hexdigest())
    stem.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ArtifactError) as err:
        load_dynamics(stem)
    _check_pickle_refusal(err.value, marker)
    assert str(stem.with_suffix(".pt")) in str(err.value)


def test_sb3_zip_with_pickled_policy_refused_in_one_line(tmp_path: Path) -> None:
    marker = tmp_path / "MARKER"
    src = zipfile.ZipFile(REPO_POLICIES / f"{VICTIM}.zip")
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as archive:
        for name in src.namelist():
            archive.writestr(name, _payload_blob(marker) if name == "policy.pth" else src.read(name))
    with pytest.raises(ArtifactError) as err:
        sb3.load_victim(evil, task=TASK, algo="ddpg")
    _check_pickle_refusal(err.value, marker)


# ----------------------------------------------------------------------------------------------------------
# 3. report --out FILE


@pytest.fixture(scope="module")
def results_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from osrl_arena.leaderboard.synthetic import synthetic_episodes

    db = tmp_path_factory.mktemp("db") / "r.db"
    con = sqlite3.connect(db)
    synthetic_episodes(0, n_episodes=2, tasks=("Reacher-v5",), attack_rates=(1.0,)).to_sql("episodes", con, index=False)
    con.close()
    return db


@pytest.mark.parametrize("below", [False, True])
def test_report_out_that_is_a_file_refused_in_one_line(
    results_db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], below: bool
) -> None:
    file = tmp_path / "report.html"
    file.write_text("keep me")
    out = file / "sub" if below else file
    assert main(["report", "--db", str(results_db), "--out", str(out), "--reps", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("osrl-arena report: error: --out "), err
    assert ("is inside" if below else "is a file") in err and "give a folder path" in err
    assert file.read_text() == "keep me"


# ----------------------------------------------------------------------------------------------------------
# 4. Every subcommand's errors name it (args.command is never overwritten by an option)


def test_ship_victim_error_names_the_subcommand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ship-victim", "--zip", str(tmp_path / "model.zip"), "--name", "x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("osrl-arena ship-victim: error:"), err


def _subcommands() -> dict[str, Any]:
    parser = build_parser()
    (action,) = [a for a in parser._subparsers._group_actions if a.dest == "command"]  # type: ignore[union-attr]
    return dict(action.choices)


def _minimal_argv(name: str, sub: Any) -> list[str]:
    """``name`` and a value for each required option (and one option of each required exclusive group)."""
    argv = [name]
    needed = [a for a in sub._actions if a.required]
    needed += [g._group_actions[0] for g in sub._mutually_exclusive_groups if g.required]
    for action in needed:
        if action.option_strings:
            argv.append(action.option_strings[0])
        if action.nargs != 0:
            argv.append(str(next(iter(action.choices))) if action.choices else "1")
    return argv


def test_every_subcommand_keeps_its_name_in_args_command() -> None:
    subcommands = _subcommands()
    assert {"ship-victim", "report", "play"} <= set(subcommands)
    parser = build_parser()
    for name, sub in subcommands.items():
        assert all(a.dest != "command" for a in sub._actions), f"{name}: an option's dest is 'command'"
        args, _ = parser.parse_known_args(_minimal_argv(name, sub))
        assert args.command == name, f"{name}: args.command is {args.command!r}"


# ----------------------------------------------------------------------------------------------------------
# 5. Role views: a malformed action is the arena's error, naming the role and both shapes


@pytest.fixture(scope="module")
def victim() -> Any:
    return sb3.load_victim(VICTIM)


def _role_env(role: str, victim: Any, **kwargs: Any) -> Any:
    from osrl_arena.env.role import role_env

    return role_env(TASK, role, {} if role == "victim" else {"victim": victim}, eps=0.1, **kwargs)


@pytest.mark.parametrize("role", ["attacker", "shield", "victim"])
def test_role_view_refuses_malformed_actions(role: str, victim: Any) -> None:
    env = _role_env(role, victim)
    env.reset(seed=0)
    size = env.action_space.shape[0]
    with pytest.raises(ArenaActionError) as err:
        env.step(np.zeros(7))
    text = _one_line(err.value)
    assert f"{role!r}" in text and "(7,)" in text and f"expected ({size},)" in text
    with pytest.raises(ArenaActionError, match="NaN") as err:
        env.step(np.full(size, np.nan))
    assert f"{role!r}" in _one_line(err.value)
    with pytest.raises(ArenaActionError, match="not an array of numbers") as err:
        env.step(["left"] * size)
    assert f"{role!r}" in _one_line(err.value)
    # A well-formed action still steps (the refusals changed nothing).
    obs, reward, *_ = env.step(np.zeros(size))
    assert obs.shape == env.observation_space.shape and np.isfinite(reward)
    env.close()


def test_nan_action_message_is_one_line_for_long_actions() -> None:
    from osrl_arena.env.threat import check_finite

    action = np.r_[np.nan, np.linspace(0.123456789, 1.0, 40)]
    with pytest.raises(ArenaActionError, match="NaN at index \\[0\\]") as err:
        check_finite("shield", action)
    _one_line(err.value)


# ----------------------------------------------------------------------------------------------------------
# 6. max_episode_steps (and history) must be whole numbers >= 1


BAD_STEPS = [-5, 2.5, 0, True, False, "7"]


@pytest.mark.parametrize("value", BAD_STEPS)
def test_arena_refuses_bad_max_episode_steps(value: Any) -> None:
    from osrl_arena.env.arena import ArenaEnv

    with pytest.raises(ArenaError, match="max_episode_steps must be a whole number >= 1") as err:
        ArenaEnv(TASK, max_episode_steps=value)
    assert repr(value) in _one_line(err.value)


def test_arena_accepts_good_max_episode_steps() -> None:
    from osrl_arena.env.arena import ArenaEnv

    assert ArenaEnv(TASK, max_episode_steps=np.int64(7)).T == 7
    assert ArenaEnv(TASK, max_episode_steps=None).T == 1000


@pytest.mark.parametrize("value", BAD_STEPS)
def test_role_view_refuses_bad_max_episode_steps_and_history(value: Any, victim: Any) -> None:
    with pytest.raises(ArenaError, match="max_episode_steps must be"):
        _role_env("attacker", victim, max_episode_steps=value)
    with pytest.raises(ArenaError, match="history must be"):
        _role_env("attacker", victim, history=value)


@pytest.mark.parametrize("value", ["0", "-5"])
def test_play_refuses_bad_max_steps(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["play", "--victim", VICTIM, "--max-steps", value]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--max-steps must be >= 1" in err, err


def test_play_refuses_non_integer_max_steps(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["play", "--victim", VICTIM, "--max-steps", "2.5"])
    assert exit_.value.code == 2 and "invalid int value: '2.5'" in capsys.readouterr().err


@pytest.mark.parametrize("value", BAD_STEPS)
def test_train_dynamics_config_refuses_bad_max_episode_steps(value: Any) -> None:
    from osrl_arena.cli.dynamics import TrainDynamicsConfig
    from osrl_arena.errors import ConfigError

    with pytest.raises(ConfigError, match="max_episode_steps must be a whole number >= 1") as err:
        TrainDynamicsConfig(victim=VICTIM, max_episode_steps=value)
    _one_line(err.value)
    assert TrainDynamicsConfig(victim=VICTIM, max_episode_steps=5).max_episode_steps == 5


@pytest.mark.parametrize("value", [-5, 2.5, True, "7"])
def test_sarsa_config_refuses_bad_max_episode_steps(value: Any) -> None:
    from osrl_arena.victims.sarsa import SarsaConfig

    with pytest.raises(ArenaError, match="--max-episode-steps must be an integer >= 0"):
        SarsaConfig(victim="zhang2020-ddpg-hopper", max_episode_steps=value)
    assert SarsaConfig(victim="zhang2020-ddpg-hopper", max_episode_steps=0).max_episode_steps == 0


# ----------------------------------------------------------------------------------------------------------
# Shipping checks a policy against SB3's own policy class holding its weights, never SB3's pickle-based load


def _zip_with_serialized_payload(tmp_path: Path, marker: Path) -> Path:
    """The shipped victim's zip with a ``:serialized:`` field in ``data`` that SB3's ``load`` would unpickle."""
    import base64
    import pickle

    out = tmp_path / "evil.zip"
    with zipfile.ZipFile(REPO_POLICIES / f"{VICTIM}.zip") as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            blob = src.read(item.filename)
            if item.filename == "data":
                data = json.loads(blob)
                data["lr_schedule"] = {":type:": "<class 'function'>",
                                       ":serialized:": base64.b64encode(pickle.dumps(_Payload(marker))).decode()}
                blob = json.dumps(data).encode()
            dst.writestr(item, blob)
    return out


def test_ship_victim_never_unpickles_the_run_s_zip(tmp_path: Path) -> None:
    marker = tmp_path / "MARKER"
    evil = _zip_with_serialized_payload(tmp_path, marker)
    import stable_baselines3

    try:  # the payload is live: SB3's own load runs it
        stable_baselines3.DDPG.load(evil, device="cpu")
    except Exception:
        pass
    assert marker.exists()
    marker.unlink()
    card = sb3.ship_victim(evil, "evil-ip", TASK, "ddpg", command="test", hyperparameters={}, timesteps=0, seed=0,
                           wall_time_s=0.0, episodes=1, policies=tmp_path / "out")
    assert card.exists() and not marker.exists()
