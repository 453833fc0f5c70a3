"""``osrl-arena play`` and its video recorder (osrl_arena/cli/play.py, osrl_arena/env/video.py)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

imageio = pytest.importorskip("imageio.v3")
pytest.importorskip("imageio_ffmpeg")

from osrl_arena.agents import Passthrough  # noqa: E402
from osrl_arena.attacks.registry import make_attacker  # noqa: E402
from osrl_arena.cli import main  # noqa: E402
from osrl_arena.env.play import play_episode  # noqa: E402
from osrl_arena.env.video import ATTACKED, BAND, CLEAN, DETECTED, StripPlot, pick_features, record_match  # noqa: E402

VICTIM = "ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"
# A small eps so the pendulum stays up for all 30 steps, and rate 0.5 so some steps are clean.
ENV = dict(task=TASK, eps=0.02, attack_rate=0.5, max_episode_steps=30)
MATCH = ["--victim", VICTIM, "--attacker", "uniform", "--eps", "0.02", "--attack-rate", "0.5", "--max-steps", "30",
         "--seed", "0"]
# InvertedPendulum renders 480 x 480; two 6-pixel bands around it, the strip plot beneath, padded to 16.
FRAME_SHAPE = (768, 512, 3)


class RoundingShield(Passthrough):
    """A toy shield that fires on some steps: it rounds x~ whenever the perceived cart position is > 0."""

    name = "rounding"

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = self._spec().perturbed_obs(obs)
        return np.round(x, 1) if obs[0, 0] > 0 else x.copy()


@pytest.fixture(scope="module")
def victim():
    from osrl_arena.victims import load_victim

    return load_victim(VICTIM)


def reference(victim, shield=None):
    return play_episode(make_attacker("uniform"), shield or Passthrough(), victim, seed=0, record_trajectory=True, **ENV)


def parse_record(line: str) -> dict[str, str]:
    return dict(re.findall(r"(\w+)=(\S+)", line.split(": ", 1)[1]))


def expected_fields(record) -> dict[str, str]:
    return {"return": f"{record.return_:.6g}", "length": str(record.length), "attacked_steps": str(record.attacked_steps),
            "detections": str(record.detections), "terminated": str(record.terminated)}


def test_play_prints_the_record_on_one_line(capsys, victim):
    assert main(["play", *MATCH]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"{TASK} seed=0 victim={VICTIM} attacker=uniform shield=passthrough-v1 eps=0.02:")
    assert parse_record(lines[0]) == expected_fields(reference(victim))


def test_play_video_writes_one_frame_per_step(tmp_path, capsys, victim):
    out = tmp_path / "match.mp4"
    assert main(["play", *MATCH, "--video", str(out), "--fps", "20"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    ref = reference(victim)
    assert ref.length == 30  # the setup keeps the pendulum up, so the clip is --max-steps long
    assert parse_record(lines[0]) == expected_fields(ref)  # the same record with or without --video
    assert lines[1] == f"wrote {out} (30 frames at 20 fps)"
    frames = imageio.imread(out)
    assert frames.shape == (30, *FRAME_SHAPE)
    assert imageio.immeta(out)["fps"] == 20


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, victim):
    out = tmp_path_factory.mktemp("video") / "match.mp4"
    record = record_match(make_attacker("uniform"), RoundingShield(), victim, out, seed=0, **ENV)
    return record, imageio.imread(out)


def test_record_equals_play_episode(recorded, victim):
    record, frames = recorded
    ref = reference(victim, RoundingShield())
    assert (record.return_, record.length, record.attacked_steps, record.detections, record.terminated) == (
        ref.return_, ref.length, ref.attacked_steps, ref.detections, ref.terminated)
    for key, value in ref.trajectory.items():
        np.testing.assert_array_equal(record.trajectory[key], value, err_msg=key)
    assert len(frames) == record.length


def _band_colour(region: np.ndarray) -> np.ndarray:
    return region.reshape(-1, 3).astype(float).mean(axis=0)


def _is(colour: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    return bool(np.abs(colour - np.asarray(rgb)).max() < 40)  # H.264 shifts colours a little


def test_borders_mark_attacked_and_detected_steps(recorded):
    record, frames = recorded
    attacked, detected = record.trajectory["attacked"], record.trajectory["detected"]
    assert attacked.any() and not attacked.all() and detected.any() and not detected.all()
    w = FRAME_SHAPE[1]
    for t, frame in enumerate(frames):
        outer = _band_colour(frame[1 : BAND - 1, 1 : w - 1])  # the top strip of the outer band
        inner = _band_colour(frame[BAND + 1 : 2 * BAND - 1, 2 * BAND + 80 : w - 2 * BAND])  # right of the label
        assert _is(outer, ATTACKED if attacked[t] else CLEAN), (t, outer)
        assert _is(inner, DETECTED if detected[t] else CLEAN), (t, inner)
    # Frames of an attacked and a clean step differ in the border region, not just somewhere.
    a, c = int(np.flatnonzero(attacked)[0]), int(np.flatnonzero(~attacked)[0])
    assert np.abs(frames[a][:BAND].astype(int) - frames[c][:BAND].astype(int)).mean() > 50


def test_gif_has_one_frame_per_step(tmp_path, victim):
    out = tmp_path / "match.gif"
    record = record_match(make_attacker("uniform"), Passthrough(), victim, out, seed=1, fps=10, features=[1],
                          **{**ENV, "max_episode_steps": 8})
    frames = imageio.imread(out)
    assert frames.shape[0] == record.length == 8
    assert frames.shape[1:3] == (640, 512)  # one panel: 504 + (34 + 24 + 66) = 628 rows, padded to 640


def test_strip_plot_moves_only_its_cursor():
    n = 20
    x = np.linspace(0, 1, n)[:, None] * np.ones((1, 3))
    traj = {"true_obs": x, "perturbed_obs": x + 0.1, "shielded_obs": x, "reward": np.ones(n),
            "attacked": np.arange(n) % 2 == 0, "detected": np.zeros(n, bool)}
    plot = StripPlot(traj, [0, 2], width=400, title="test")
    base = plot.base.copy()
    a, b = plot.at(3), plot.at(15)
    assert a.shape == b.shape == base.shape and base.shape[1] == 400
    np.testing.assert_array_equal(plot.base, base)  # drawing a cursor leaves the base image alone
    changed = np.flatnonzero((a != b).any(axis=(0, 2)))
    assert 0 < len(changed) <= 4  # two 2-pixel cursor columns, nothing else
    assert changed[0] < changed[-1] - 1


def test_pick_features_prefers_the_attacked_ones():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 5))
    xt = x.copy()
    xt[:, 3] += 0.5
    assert pick_features({"true_obs": x, "perturbed_obs": xt}, 1) == [3]
    x[:, 4] *= 10  # no perturbation: the features that vary most
    assert pick_features({"true_obs": x, "perturbed_obs": x}, 2)[-1] == 4


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--attacker", "nope"], "unknown attacker 'nope'"),
        (["--shield", "nope"], "unknown shield preset 'nope'"),
        (["--victim", "nobody-at-all"], "no shipped victim named 'nobody-at-all'"),
        (["--eps", "-1"], "eps must be finite and >= 0"),
        (["--schedule", "nope"], "schedule must be one of"),
        (["--max-steps", "0"], "--max-steps must be >= 1"),
        (["--video", "match.avi"], "video file must end in .mp4 or .gif"),
        (["--video", "no/such/folder/match.mp4"], "does not exist"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, extra, message):
    assert main(["play", "--victim", VICTIM, "--max-steps", "3", *extra]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert err[0].startswith("osrl-arena play: error: ") and message in err[0], err[0]
    assert captured.out == ""


def test_bad_feature_index_exits_2(tmp_path, capsys):
    argv = ["play", "--victim", VICTIM, "--max-steps", "3", "--video", str(tmp_path / "m.mp4"), "--features", "7"]
    assert main(argv) == 2
    assert "features must be indices in [0, 4)" in capsys.readouterr().err


def test_missing_gl_is_one_clear_line(tmp_path):
    # MUJOCO_GL is read when mujoco is first imported, so this needs a fresh process. OSMesa is not installed
    # on these machines (the reason the project renders with EGL); where it is, there is no failure to see.
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    argv = [sys.executable, "-m", "osrl_arena.cli", "play", "--victim", VICTIM, "--max-steps", "3",
            "--video", str(tmp_path / "m.mp4")]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60, cwd=Path(__file__).parents[1])
    if proc.returncode == 0:
        pytest.skip("OSMesa renders on this machine")
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "offscreen rendering failed with MUJOCO_GL=osmesa" in err[0], proc.stderr
