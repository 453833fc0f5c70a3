"""Subcommands ``leaderboard`` and ``report`` of ``osrl-arena``.

Heavy imports (pandas, scipy, matplotlib) happen inside the ``run`` functions, so ``osrl-arena --help``
stays cheap.
"""

from __future__ import annotations

import argparse


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", required=True, action="append", metavar="PATH",
                   help="results store: SQLite file with an `episodes` table, or a CSV export of one; repeat to "
                        "join several (e.g. the exports in docs/data/)")
    p.add_argument("--task", default=None, metavar="T", help="only this task (Gymnasium id); default all")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap and of the ladder's match order")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples per interval")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "leaderboard",
        help="print the leaderboard of a results store",
        description="Print, per (task, eps), the attacker x shield matrix of mean normalised return with "
        "95%% CIs, shields ranked by worst case and by the zero-sum game, attackers by damage, then the "
        "openskill ladder.",
    )
    _common(p)
    p.add_argument("--by", choices=("auto", "shield", "defender"), default="auto",
                   help="matrix columns: shields, or victim+shield defenders (auto: defenders where a task has several victims)")
    p.set_defaults(run=run_leaderboard)

    p = subparsers.add_parser(
        "report",
        help="write the leaderboard as Markdown + one self-contained HTML page",
        description="Write DIR/leaderboard.html (one file that opens offline: a summary table per task and eps, "
        "then interactive frontiers and heatmaps, static frontiers), DIR/leaderboard.md and DIR/summary.csv (with "
        "the full ids) and DIR/figures/*.png.",
    )
    _common(p)
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the report (created if missing)")
    p.add_argument("--raw", action="store_true", help="plot raw returns, not normalised ones, in Figure 5")
    p.set_defaults(run=run_report)


def run_leaderboard(args: argparse.Namespace) -> int:
    from osrl_arena.leaderboard.io import load_stores
    from osrl_arena.leaderboard.tables import leaderboard_text

    df = load_stores(args.db)
    print(leaderboard_text(df, args.task, by=args.by, rng=args.seed, reps=args.reps), end="")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from osrl_arena.leaderboard.io import check_report_folder, load_stores

    check_report_folder(args.out)  # before loading the store (and the plotting libraries)
    from osrl_arena.leaderboard.report import write_report

    df = load_stores(args.db)
    md, page = write_report(df, args.out, args.task, rng=args.seed, reps=args.reps,
                            figure5_value="return" if args.raw else "norm_return")
    print(f"wrote {md}\nwrote {page}")
    return 0
