"""Attacker subcommands of ``osrl-arena``: ``train-attacker`` and ``ship-attacker``.

::

    osrl-arena train-attacker --victim ddpg-invertedpendulum --eps 1.5 --timesteps 300000 \\
        --run runs/attackers/ddpg-invertedpendulum-eps1.5 --ship attacker-ddpg-invertedpendulum-eps1.5
    osrl-arena ship-attacker --run runs/attackers/ddpg-invertedpendulum-eps1.5 --name attacker-...

Re-running the same ``train-attacker`` command resumes the run (``--timesteps`` may grow). User errors
(an unknown victim or shield preset, eps <= 0, a run folder holding another config) are one line on stderr
and exit code 2. Heavy imports (stable-baselines3, gymnasium) happen inside the subcommands.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

_TYPES: dict[str, type] = {"str": str, "int": int, "float": float, "str | None": str, "float | None": float,
                           "int | None": int}


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--run``, one option per field of ``AttackerTrainConfig``, and the shipping options.

    The run folder is stored as ``args.run_dir``: ``args.run`` is the dispatcher's subcommand function.
    """
    from osrl_arena.attacks.training import AttackerTrainConfig

    parser.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True,
                        help="run folder (checkpoints, TensorBoard logs, best model)")
    for f in dataclasses.fields(AttackerTrainConfig):
        flag = "--" + f.name.replace("_", "-")
        text = f.metadata.get("help", "")
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            parser.add_argument(flag, required=True, help=text)
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if str(f.type) == "bool":
            parser.add_argument(flag, action="store_true", help=text)
        elif str(f.type) == "list[int]":
            parser.add_argument(flag, type=int, nargs="+", default=default, help=f"{text} (default: {default})")
        else:
            kind = _TYPES.get(str(f.type))
            if kind is None:  # a new field of a type this builder does not know: say so rather than guess
                raise TypeError(f"add_train_arguments: no option type for AttackerTrainConfig.{f.name}: {f.type}")
            parser.add_argument(flag, type=kind, default=default, help=f"{text} (default: {default})")
    parser.add_argument("--ship", metavar="NAME", help="when training ends, ship the attacker as policies/NAME.zip")
    _add_ship_options(parser)


def _add_ship_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--which", choices=("best", "final"),
                        help="ship final.zip (default once the run has finished) or best/model.zip (lowest periodic victim return)")
    parser.add_argument("--ship-episodes", type=int, default=20,
                        help="seeded episodes of the card's evaluation (default: 20)")
    parser.add_argument("--policies", type=Path, help="destination folder (default: $OSRL_ARENA_POLICIES or policies/)")
    parser.add_argument("--overwrite", action="store_true", help="replace an attacker of the same name")
    parser.add_argument("--notes", default="", help="free text for the card")


def build_train_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The stand-alone parser of ``scripts/train_attacker.py`` (same options as ``osrl-arena train-attacker``)."""
    parser = argparse.ArgumentParser(
        description=description or "Train (or resume) a learned attacker.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_train_arguments(parser)
    return parser


def _ship(args: argparse.Namespace, name: str) -> int:
    from osrl_arena.attacks.training import ship_attacker

    card_path = ship_attacker(args.run_dir, name, which=args.which, episodes=args.ship_episodes,
                              policies=args.policies, overwrite=args.overwrite, notes=args.notes)
    card = json.loads(card_path.read_text())
    ev = card["evaluation"]
    print(
        f"shipped {card['name']} ({card['task']}, victim {card['victim']}, shield {card['shield']}, "
        f"eps {card['eps']:g}, rate {card['attack_rate']:g}, {card['timesteps']} steps): "
        f"{card_path.with_suffix('.zip')} ({card['zip_bytes'] / 1024:.0f} KiB); victim return over "
        f"{ev['episodes']} episodes: learned {ev['learned']['mean']:.1f} ± {ev['learned']['std']:.1f}, "
        f"uniform {ev['uniform']['mean']:.1f} ± {ev['uniform']['std']:.1f}, "
        f"clean {ev['clean']['mean']:.1f} ± {ev['clean']['std']:.1f}; card {card_path}"
    )
    return 0


def run_train(args: argparse.Namespace) -> int:
    """Train or resume the attacker the parsed ``args`` describe; ship it with ``--ship``."""
    from osrl_arena.attacks.training import AttackerTrainConfig, train_attacker

    if args.ship_episodes < 1:
        raise ValueError(f"--ship-episodes must be >= 1, got {args.ship_episodes}")
    names = [f.name for f in dataclasses.fields(AttackerTrainConfig)]
    cfg = AttackerTrainConfig(**{name: getattr(args, name) for name in names})
    final = train_attacker(cfg, Path(args.run_dir))
    print(f"done: {final}")
    return _ship(args, args.ship) if args.ship else 0


def run_ship(args: argparse.Namespace) -> int:
    """``ship-attacker``: slimmed zip + card (with its 20-episode evaluation) into the policies folder."""
    return _ship(args, args.name)


def register(subparsers: Any) -> None:
    """Add ``train-attacker`` and ``ship-attacker`` to the ``osrl-arena`` command."""
    train = subparsers.add_parser(
        "train-attacker", help="train (or resume) a learned attacker with PPO against a fixed victim and shield",
        description="Train a learned (ATLA / SA-RL style) attacker with PPO in the arena's attacker role view; "
        "re-run the same command to resume.",
    )
    add_train_arguments(train)
    train.set_defaults(run=run_train)

    ship = subparsers.add_parser(
        "ship-attacker", help="copy a trained attacker into policies/ with its card",
        description="Slim a train-attacker run's model into policies/NAME.zip, evaluate it against the victim "
        "(learned vs clean vs uniform noise, seeded episodes), write NAME.json.",
    )
    ship.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True, help="a train-attacker run folder")
    ship.add_argument("--name", required=True, help="attacker name, e.g. attacker-ddpg-hopper-eps1")
    _add_ship_options(ship)
    ship.set_defaults(run=run_ship)
