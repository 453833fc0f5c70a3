"""Keep and evaluate every checkpoint of a victim training run as it appears (50 seeded episodes each).

    python scripts/watch_checkpoints.py --run runs/victims/ddpg-hopper-s0

A run's ``best/`` model is picked on a few evaluation episodes (5 by default), a noisy choice for a task
where a policy sometimes falls. This keeps a copy of each checkpoint in ``RUN/snapshots/STEPS.zip`` and
appends its natural return over ``--episodes`` seeded episodes (the card's protocol: seeds 0, 1, ...) to
``RUN/snapshots/evals.csv``, so the victim to ship can be chosen on the card's own measure:
``osrl-arena ship-victim --run RUN --which STEPS --name NAME``.
Runs until the run writes ``final.zip`` (or once, with ``--once``); safe to restart.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

from osrl_arena.errors import ArenaError
from osrl_arena.victims import evaluate_victim
from osrl_arena.victims.training import checkpoint_steps


def snapshot(run: Path, keep: Path) -> int | None:
    """Copy the run's current checkpoint to ``keep/STEPS.zip``; its step count, or None if none is new."""
    model = run / "checkpoint" / "model.zip"
    steps = checkpoint_steps(run)
    if steps is None or not model.exists():
        return None
    target = keep / f"{steps}.zip"
    if target.exists():
        return None
    tmp = target.with_suffix(".part")
    shutil.copyfile(model, tmp)
    # The checkpoint is written model first, meta last: if meta moved on while we copied, try again later.
    if checkpoint_steps(run) != steps:
        tmp.unlink()
        return None
    tmp.rename(target)
    return steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a train-victim run folder")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--poll-s", type=float, default=30.0, help="seconds between looks at the checkpoint")
    parser.add_argument("--once", action="store_true", help="snapshot and evaluate the current checkpoint, then stop")
    args = parser.parse_args(argv)
    run = Path(args.run)
    config_file = run / "config.json"
    if not config_file.exists():
        print(f"watch_checkpoints: {run} is not a train-victim run (no config.json); pass --run RUN", file=sys.stderr)
        return 2
    task = json.loads(config_file.read_text())["task"]
    keep = run / "snapshots"
    keep.mkdir(exist_ok=True)
    log = keep / "evals.csv"
    if not log.exists():
        log.write_text("timesteps,mean,std,episodes\n")
    while True:
        steps = snapshot(run, keep)
        if steps is not None:
            try:
                returns = evaluate_victim(keep / f"{steps}.zip", args.episodes, trust=True, task=task)
            except ArenaError as err:  # a checkpoint torn by a crash: say so, keep watching
                print(f"watch_checkpoints: {steps} steps: {err}", file=sys.stderr, flush=True)
            else:
                with log.open("a", newline="") as fh:
                    csv.writer(fh).writerow([steps, round(returns.mean(), 2), round(returns.std(), 2), args.episodes])
                print(f"{run.name} {steps} steps: {returns.mean():.1f} ± {returns.std():.1f} "
                      f"over {args.episodes} episodes", flush=True)
        if args.once or (run / "final.zip").exists():
            return 0
        time.sleep(args.poll_s)


if __name__ == "__main__":
    sys.exit(main())
