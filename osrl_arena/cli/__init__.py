"""The ``osrl-arena`` command: the top layer, and the only one that knows every subcommand.

Each subcommand module of this package (listed in ``_AREAS``: ``play``, ``victims``, ``dynamics``,
``attacks``, ``tournament``, ``leaderboard``, ``psro``) registers its subcommands through a ``register(subparsers)``
function, so this file only dispatches. A subcommand is a function ``run(args) -> int``; user errors
(:class:`osrl_arena.errors.ArenaError`, ``ValueError``, and ``OSError`` such as a missing file or a folder
given for a file) become one line on stderr, naming the subcommand, and exit code 2. SIGTERM stops a
command as Ctrl-C does (what is already saved stays; exit 143, Ctrl-C 130).

``python -m osrl_arena.cli`` runs :func:`main` (``__main__.py``), as the ``osrl-arena`` script does.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

_AREAS = (
    "osrl_arena.cli.play",
    "osrl_arena.cli.victims",
    "osrl_arena.cli.dynamics",
    "osrl_arena.cli.attacks",
    "osrl_arena.cli.tournament",
    "osrl_arena.cli.leaderboard",
    "osrl_arena.cli.psro",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="osrl-arena", description="Attacks on RL observations meet the shields against them.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _AREAS:  # a missing area is an error, not a silently absent subcommand
        importlib.import_module(module).register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that it unwinds (and cleans up) as on Ctrl-C."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    # One torch thread per process: on 2 cores, batch-1 MLP calls are slower with more (measured).
    import torch

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError) as err:
        message = " ".join(str(err).split())  # one line, whatever the library put in it
        print(f"osrl-arena {args.command}: error: {message}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"osrl-arena {args.command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"osrl-arena {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)

