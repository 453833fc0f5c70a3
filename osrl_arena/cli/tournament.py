"""``osrl-arena tournament`` and ``osrl-arena export``."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "tournament",
        help="play an attacker x shield tournament into a results store (resumable)",
        description="Play every missing episode of a tournament config into an SQLite store. Ctrl-C or a kill "
        "loses nothing already played; running the same command again plays only what is missing.",
    )
    p.add_argument("config", nargs="?", help="tournament TOML file (or use --preset)")
    p.add_argument("--preset", help="a packaged tournament: quick or paper")
    p.add_argument("--db", required=True, help="SQLite results store (created if missing)")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="local processes (default) or Ray")
    p.add_argument("--address", help="with --backend ray: the address of an existing Ray cluster")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--leaderboard", action="store_true", help="print the leaderboard when done")
    p.set_defaults(run=_tournament)

    e = sub.add_parser("export", help="export a results store to CSV, Parquet or JSON")
    e.add_argument("--db", required=True)
    e.add_argument("--out", required=True, help="output file: .csv, .parquet or .json")
    e.set_defaults(run=_export)


def _tournament(args: argparse.Namespace) -> int:
    from osrl_arena.tournament.config import load
    from osrl_arena.tournament.runner import run_tournament

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.address and args.backend != "ray":
        raise ValueError("--address joins a Ray cluster: use it with --backend ray")
    t = load(args.config, args.preset)
    print(f"tournament {t.name}: {len(t.cells)} cells x {t.episodes} episodes ({t.source})", file=sys.stderr)
    if t.size_warning():
        print(t.size_warning(), file=sys.stderr)
    summary = run_tournament(t, args.db, backend=args.backend, workers=args.workers, address=args.address,
                             progress=not args.no_progress)
    wall = summary.get("wall_s")
    print(
        f"played {summary['cells_played']} cells ({summary['episodes']} episodes), "
        f"{summary['cells_skipped']} already in {args.db}"
        + (f", {summary['cells_by_others']} by another run on it" if summary.get("cells_by_others") else "")
        + (f", in {wall:.1f} s" if wall else ""),
        file=sys.stderr,
    )
    if args.leaderboard:
        from osrl_arena.leaderboard.io import load_episodes
        from osrl_arena.leaderboard.tables import leaderboard_text

        df = load_episodes(args.db)
        print(leaderboard_text(df[df["tournament"] == t.name]))
    return 0


def _export(args: argparse.Namespace) -> int:
    from osrl_arena.tournament.store import export

    out = export(args.db, args.out)
    print(f"wrote {out}")
    return 0
