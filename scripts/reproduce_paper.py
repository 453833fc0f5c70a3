"""Reproduce Table 1 of the OSRL paper: our returns next to the paper's, per task, eps and attack rate.

    python scripts/reproduce_paper.py --db runs/paper.db                        # table from a store
    python scripts/reproduce_paper.py --db runs/paper.db --run --out runs/paper.md
    python scripts/reproduce_paper.py --db runs/paper_smoke.db --run --episodes 2

With ``--run`` it first plays the ``paper`` tournament preset into ``--db`` with
``osrl-arena tournament --preset paper`` (resumable: a second run plays only what is missing) and prints
the wall time; then it prints the table (osrl_arena.leaderboard.paper_table) and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.io import load_episodes
from osrl_arena.leaderboard.paper_table import DEFENDERS, EXTRA_DEFENDERS, check_claims, markdown_table


@dataclass
class Args:
    db: str = field(metadata={"help": "SQLite results store (created by --run if missing)"})
    run: bool = field(default=False, metadata={"help": "first play the paper preset into --db (resumable)"})
    out: str | None = field(default=None, metadata={"help": "also write the Markdown table to this file"})
    episodes: int | None = field(
        default=None,
        metadata={"help": "episodes per cell: with --run, play this many instead of the preset's; the table "
                          "uses episodes 0..N-1 only"},
    )
    tournament: str = field(default="paper", metadata={"help": "the tournament whose rows make the table"})
    attacker: str = field(default="fgsm-critic", metadata={"help": "the attacker of the attacked cells"})
    extra: bool = field(default=False, metadata={"help": "add the SA-DDPG (SGLD) and OSRL (calibrated) columns"})
    ci: bool = field(default=False, metadata={"help": "cells as mean [95%% bootstrap CI] instead of mean ± std"})
    claims: str | None = field(default=None, metadata={"help": "also test the paper's four claims; write them here"})


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for f in fields(Args):
        flag = f"--{f.name}"
        if f.type == "bool":
            p.add_argument(flag, action="store_true", help=f.metadata["help"])
        elif f.name == "db":
            p.add_argument(flag, required=True, help=f.metadata["help"])
        else:
            p.add_argument(flag, type=int if f.name == "episodes" else str, default=f.default, help=f.metadata["help"])
    args = Args(**vars(p.parse_args(argv)))
    if args.episodes is not None and args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    return args


def tournament_command(db: str, config: str | None = None) -> list[str]:
    """The ``osrl-arena tournament`` command line: the paper preset, or ``config`` (the preset, re-sized)."""
    exe = shutil.which("osrl-arena")
    base = [exe] if exe else [sys.executable, "-m", "osrl_arena.cli"]
    return base + ["tournament", *([config] if config else ["--preset", "paper"]), "--db", db]


def resized_preset(episodes: int, directory: Path) -> Path:
    """The paper preset with ``episodes`` per cell, written under ``directory``; its name stays ``paper``,
    so the episodes it plays are the same rows the preset would play (and resume each other)."""
    text = resources.files("osrl_arena").joinpath("presets", "paper.toml").read_text()
    text, count = re.subn(r"(?m)^episodes\s*=\s*\d+", f"episodes = {episodes}", text)
    if count != 1:
        raise ArenaError("the paper preset has no top-level `episodes = N` line to re-size; edit it or drop --episodes")
    path = directory / "paper.toml"
    path.write_text(text)
    return path


def run_tournament(db: str, episodes: int | None) -> float:
    """Play the paper preset into ``db``; returns the wall time in seconds."""
    with tempfile.TemporaryDirectory() as tmp:
        config = str(resized_preset(episodes, Path(tmp))) if episodes is not None else None
        cmd = tournament_command(db, config)
        print("$ " + " ".join(cmd), file=sys.stderr)
        start = time.perf_counter()
        done = subprocess.run(cmd, check=False)
        wall = time.perf_counter() - start
    print(f"paper tournament: {wall:.1f} s wall time (exit code {done.returncode})", file=sys.stderr)
    if done.returncode != 0:
        raise ArenaError(f"`{' '.join(cmd)}` failed with exit code {done.returncode}; rerun to resume")
    return wall


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.run:
            run_tournament(args.db, args.episodes)
        df = load_episodes(args.db)
        if "tournament" in df.columns:
            if args.tournament not in set(df["tournament"]):
                found = ", ".join(sorted(set(df["tournament"].astype(str))))
                raise ArenaError(f"{args.db} has no rows of tournament {args.tournament!r} (found: {found}); "
                                 "pass --tournament NAME or --run")
            df = df[df["tournament"] == args.tournament]
        if args.episodes is not None:
            df = df[df["episode"].astype(int) < args.episodes]
        defenders = DEFENDERS + (EXTRA_DEFENDERS if args.extra else ())
        text = markdown_table(df, attacker=args.attacker, defenders=defenders, ci=args.ci)
        claims = check_claims(df, attacker=args.attacker) if args.claims else []
    except ArenaError as err:
        print(f"reproduce_paper: error: {err}", file=sys.stderr)
        return 2
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}", file=sys.stderr)
    if args.claims:
        Path(args.claims).parent.mkdir(parents=True, exist_ok=True)
        Path(args.claims).write_text("\n".join(claims) + "\n")
        print("\n".join(claims))
        print(f"wrote {args.claims}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
