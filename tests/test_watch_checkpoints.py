"""scripts/watch_checkpoints.py: every checkpoint of a run kept once and evaluated on seeded episodes."""

from __future__ import annotations

import csv
import json
import runpy
import shutil
from pathlib import Path

import numpy as np

from osrl_arena.victims import evaluate_victim

REPO = Path(__file__).resolve().parents[1]
WATCH = runpy.run_path(str(REPO / "scripts" / "watch_checkpoints.py"))["main"]


def _fake_run(tmp_path: Path, steps: int) -> Path:
    run = tmp_path / "run"
    (run / "checkpoint").mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"task": "InvertedPendulum-v5"}))
    shutil.copyfile(REPO / "policies" / "ddpg-invertedpendulum.zip", run / "checkpoint" / "model.zip")
    (run / "checkpoint" / "meta.json").write_text(json.dumps({"timesteps": steps}))
    return run


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "snapshots" / "evals.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_each_checkpoint_is_kept_and_evaluated_once(tmp_path):
    run = _fake_run(tmp_path, 1000)
    assert WATCH(["--run", str(run), "--once", "--episodes", "2"]) == 0
    assert WATCH(["--run", str(run), "--once", "--episodes", "2"]) == 0  # nothing new: no second row
    rows = _rows(run)
    assert [r["timesteps"] for r in rows] == ["1000"]
    kept = run / "snapshots" / "1000.zip"
    assert kept.read_bytes() == (run / "checkpoint" / "model.zip").read_bytes()
    expected = evaluate_victim(kept, 2, trust=True, task="InvertedPendulum-v5")
    assert float(rows[0]["mean"]) == round(float(np.mean(expected)), 2)
    _fake_run(tmp_path, 2000)
    assert WATCH(["--run", str(run), "--once", "--episodes", "2"]) == 0
    assert [r["timesteps"] for r in _rows(run)] == ["1000", "2000"]


def test_a_folder_that_is_not_a_run_is_refused(tmp_path, capsys):
    assert WATCH(["--run", str(tmp_path), "--once"]) == 2
    err = capsys.readouterr().err
    assert "not a train-victim run" in err and err.count("\n") == 1
