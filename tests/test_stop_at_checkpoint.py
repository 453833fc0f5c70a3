"""scripts/stop_at_checkpoint.py: waits for a new checkpoint, stops the run's trainer, trims progress.csv."""

from __future__ import annotations

import json
import runpy
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _script() -> dict:
    return runpy.run_path(str(REPO / "scripts" / "stop_at_checkpoint.py"))


def _fake_trainer(run: Path) -> subprocess.Popen:
    # A process whose command line looks like `train_victim.py --run RUN`; it ignores SIGINT, as a job started
    # in the background by a non-interactive shell does.
    code = "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\nwhile True: time.sleep(0.1)"
    return subprocess.Popen([sys.executable, "-c", code, "train_victim.py", "--run", str(run)])


def test_stops_the_trainer_after_the_next_checkpoint_and_trims(tmp_path: Path) -> None:
    script = _script()
    run, other = tmp_path / "run", tmp_path / "other"
    (run / "checkpoint").mkdir(parents=True)
    (run / "checkpoint" / "meta.json").write_text(json.dumps({"timesteps": 20000, "wall_s": 1.0}))
    (run / "progress.csv").write_text("10000,1.0,5.0,1.0\n20000,2.0,6.0,1.0\n30000,3.0,7.0,1.0\n40000,4.0,8.0,1.0\n")
    proc, bystander = _fake_trainer(run), _fake_trainer(other)
    try:
        time.sleep(0.5)
        assert script["trainer_pids"](run) == [proc.pid]

        def checkpoint() -> None:
            time.sleep(1.0)
            (run / "checkpoint" / "meta.json").write_text(json.dumps({"timesteps": 30000, "wall_s": 3.0}))

        writer = threading.Thread(target=checkpoint)
        writer.start()
        assert script["main"](["--run", str(run), "--poll-s", "0.1"]) == 0
        writer.join()
        assert proc.wait(timeout=10) != 0  # ended by the signal
        assert bystander.poll() is None  # another run's trainer is left alone
        rows = (run / "progress.csv").read_text().splitlines()
        assert [r.split(",")[0] for r in rows] == ["10000", "20000", "30000"]
    finally:
        for p in (proc, bystander):
            p.kill()
            p.wait()


def test_no_trainer_is_exit_2(tmp_path: Path, capsys) -> None:
    assert _script()["main"](["--run", str(tmp_path / "none"), "--now"]) == 2
    err = capsys.readouterr().err
    assert "no train_victim process" in err and err.count("\n") == 1
