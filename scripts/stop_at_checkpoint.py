"""Stop a victim training run right after its next checkpoint, so the committed state resumes cleanly.

    python scripts/stop_at_checkpoint.py --run runs/victims/sa-ddpg-std-hopper-s0

Waits until ``RUN/checkpoint/meta.json`` names a new step count, then stops the ``train_victim`` process
training RUN (SIGTERM, then SIGKILL after ``--grace-s``; SIGINT would not do, a job started in the background
by a non-interactive shell ignores it) and drops the rows of ``RUN/progress.csv`` past the checkpoint, which
the resumed run writes again. ``--now`` stops at once (losing the steps since the last checkpoint).
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import sys
import time
from pathlib import Path

from osrl_arena.victims.training import checkpoint_steps


def trainer_pids(run: Path) -> list[int]:
    """PIDs of processes whose command line trains ``run`` (``train_victim.py`` or ``osrl-arena train-victim``)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args if a]
        trains = any(w.endswith("train_victim.py") or w == "train-victim" for w in words)
        if trains and any(Path(w) == run for w in words):
            pids.append(int(entry.name))
    return pids


def trim_progress(run: Path, steps: int) -> int:
    """Drop the rows of ``run/progress.csv`` past ``steps``; the number dropped."""
    path = run / "progress.csv"
    if not path.exists():
        return 0
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    kept = [r for r in rows if not (r and r[0].strip().isdigit() and int(r[0]) > steps)]
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        csv.writer(fh).writerows(kept)
    os.replace(tmp, path)
    return len(rows) - len(kept)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path)
    parser.add_argument("--now", action="store_true", help="stop without waiting for a new checkpoint")
    parser.add_argument("--poll-s", type=float, default=2.0)
    parser.add_argument("--grace-s", type=float, default=30.0, help="seconds between SIGTERM and SIGKILL")
    args = parser.parse_args(argv)
    pids = trainer_pids(args.run)
    if not pids:
        print(f"stop_at_checkpoint: no train_victim process is training {args.run}", file=sys.stderr)
        return 2
    start = checkpoint_steps(args.run)
    while not args.now and checkpoint_steps(args.run) == start:
        time.sleep(args.poll_s)
    for pid in pids:
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + args.grace_s
    while left := trainer_pids(args.run):
        if time.monotonic() > deadline:
            for pid in left:
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
    steps = checkpoint_steps(args.run)
    dropped = trim_progress(args.run, steps) if steps is not None else 0
    print(f"{args.run}: stopped at its {steps}-step checkpoint; {dropped} progress row(s) past it dropped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
