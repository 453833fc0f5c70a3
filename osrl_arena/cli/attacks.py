"""Subcommands of ``osrl-arena`` that train a role: ``train-attacker``, ``ship-attacker``, ``train-shield``,
``ship-shield``, and ``scan-attacker`` (the best-response recipe: :mod:`osrl_arena.attacks.scan`).

::

    osrl-arena train-attacker --victim ddpg-invertedpendulum --eps 1.5 --timesteps 300000 \\
        --run runs/attackers/ddpg-invertedpendulum-eps1.5 --ship attacker-ddpg-invertedpendulum-eps1.5
    osrl-arena ship-attacker --run runs/attackers/ddpg-invertedpendulum-eps1.5 --name attacker-...
    osrl-arena scan-attacker --victim zhang2020-ddpg-hopper --eps 0.075 --eps-unit scale --timesteps 1000000 \
        --snapshot-every 250000 --workers 2 --run runs/scans/hopper --ship br-zhang2020-ddpg-hopper-scan
    osrl-arena train-shield --victim ddpg-invertedpendulum --attacker "mix(uniform:0.5,fgsm-critic:0.5)" \\
        --run runs/shields/ddpg-invertedpendulum --ship shield-ddpg-invertedpendulum

Both train PPO in a role view (:mod:`osrl_arena.attacks.training`). Re-running the same command resumes the
run (``--timesteps`` may grow). User errors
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


def add_train_arguments(parser: argparse.ArgumentParser, role: str = "attacker", skip: tuple[str, ...] = (),
                        defaults: dict[str, Any] | None = None) -> None:
    """Add ``--run``, one option per field of ``RoleTrainConfig`` that a ``role`` run takes (but ``skip``; with
    ``defaults`` in place of the config's), and the shipping options.

    The run folder is stored as ``args.run_dir``: ``args.run`` is the dispatcher's subcommand function.
    """
    from osrl_arena.attacks.training import NOT_FOR_ROLE, RoleTrainConfig

    parser.set_defaults(role=role)
    parser.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True,
                        help="run folder (checkpoints, TensorBoard logs, best model)")
    for f in dataclasses.fields(RoleTrainConfig):
        if f.name in NOT_FOR_ROLE[role] or f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        text = f.metadata.get("help", "")
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            parser.add_argument(flag, required=True, help=text)
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        default = (defaults or {}).get(f.name, default)
        if str(f.type) == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {'on' if default else 'off'})")
        elif str(f.type) == "list[int]":
            parser.add_argument(flag, type=int, nargs="+", default=default, help=f"{text} (default: {default})")
        else:
            kind = _TYPES.get(str(f.type))
            if kind is None:  # a new field of a type this builder does not know: say so rather than guess
                raise TypeError(f"add_train_arguments: no option type for RoleTrainConfig.{f.name}: {f.type}")
            parser.add_argument(flag, type=kind, default=default, help=f"{text} (default: {default})")
    parser.add_argument("--ship", metavar="NAME", help=f"when training ends, ship the {role} as policies/NAME.zip")
    _add_ship_options(parser)


def _add_ship_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--which", choices=("best", "final"),
                        help="ship final.zip (default once the run has finished) or best/model.zip (best periodic victim return)")
    parser.add_argument("--ship-episodes", type=int, default=20,
                        help="seeded episodes of the card's evaluation (default: 20)")
    parser.add_argument("--policies", type=Path, help="destination folder (default: $OSRL_ARENA_POLICIES or policies/)")
    parser.add_argument("--overwrite", action="store_true", help="replace a policy of the same name")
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
    from osrl_arena.attacks.training import ship_role

    config = Path(args.run_dir) / "config.json"
    if config.is_file():
        run_role = json.loads(config.read_text()).get("role", "attacker")
        if run_role != args.role:
            raise ValueError(f"{args.run_dir} holds a {run_role} run; ship it with `osrl-arena ship-{run_role}`")
    card_path = ship_role(args.run_dir, name, which=args.which, episodes=args.ship_episodes,
                          policies=args.policies, overwrite=args.overwrite, notes=args.notes)
    card = json.loads(card_path.read_text())
    ev = card["evaluation"]

    def ret(key: str) -> str:
        return f"{ev[key]['mean']:.1f} ± {ev[key]['std']:.1f}"

    if card["role"] == "attacker":
        against = f"shield {card['shield']}"
        scores = f"learned {ret('learned')}, uniform {ret('uniform')}, clean {ret('clean')}"
    else:
        against = f"attacker {card['attacker']}"
        scores = (f"behind the learned shield {ret('learned')} (clean {ret('learned_clean')}), behind passthrough "
                  f"{ret('passthrough')} (clean {ret('passthrough_clean')})")
    print(
        f"shipped {card['name']} ({card['task']}, victim {card['victim']}, {against}, "
        f"eps {card['eps']:g}, rate {card['attack_rate']:g}, {card['timesteps']} steps): "
        f"{card_path.with_suffix('.zip')} ({card['zip_bytes'] / 1024:.0f} KiB); victim return over "
        f"{ev['episodes']} episodes: {scores}; card {card_path}"
    )
    return 0


def run_train(args: argparse.Namespace) -> int:
    """Train or resume the attacker or shield the parsed ``args`` describe; ship it with ``--ship``."""
    from osrl_arena.attacks.training import RoleTrainConfig, train_role

    if args.ship_episodes < 1:
        raise ValueError(f"--ship-episodes must be >= 1, got {args.ship_episodes}")
    names = [f.name for f in dataclasses.fields(RoleTrainConfig) if hasattr(args, f.name)]
    cfg = RoleTrainConfig(**{name: getattr(args, name) for name in names})
    final = train_role(cfg, Path(args.run_dir))
    print(f"done: {final}")
    return _ship(args, args.ship) if args.ship else 0


#: What a scan varies (its own options) and the recipe's defaults for the rest (ATLA's adversary settings).
_SCANNED = ("learning_rate", "ent_coef", "seed")
_SCAN_DEFAULTS = {"clip_range": 0.4, "lr_schedule": "linear", "timesteps": 1_000_000, "snapshot_every": 250_000,
                  "normalize": True, "n_envs": 1, "rows": 16, "n_steps": 256, "batch_size": 512,
                  "checkpoint_every": 40_960, "eval_every": 81_920, "eval_episodes": 16}


def run_scan(args: argparse.Namespace) -> int:
    """``scan-attacker``: train (or resume) the scan, judge every snapshot, ship the strongest with ``--ship``."""
    from osrl_arena.attacks.scan import evaluate_scan, parse_grid, ship_scan, train_scan
    from osrl_arena.attacks.training import RoleTrainConfig

    if args.which:
        raise ValueError("a scan ships the snapshot its selection picks: --which does not apply (drop it)")
    if args.select_episodes < 1:
        raise ValueError(f"--select-episodes must be >= 1, got {args.select_episodes}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    names = [f.name for f in dataclasses.fields(RoleTrainConfig) if hasattr(args, f.name) and f.name not in _SCANNED]
    base = RoleTrainConfig(**{name: getattr(args, name) for name in names})
    grid = parse_grid(args.learning_rates, args.ent_coefs, args.seeds)
    train_scan(base, grid, args.run_dir, workers=args.workers)
    record = evaluate_scan(base, grid, args.run_dir, episodes=args.select_episodes, workers=args.workers)
    best = record["selected"]
    print(f"selected {best['candidate']} {best['which']} ({best['timesteps']} steps, {best['mode']}): victim return "
          f"{best['deterministic']['mean']:.1f} over {record['episodes']} episodes acting on the mean, "
          f"{best['sampled']['mean']:.1f} sampling; {Path(args.run_dir) / 'scan.json'}")
    if not args.ship:
        return 0
    card_path = ship_scan(args.run_dir, args.ship, episodes=args.ship_episodes, policies=args.policies,
                          overwrite=args.overwrite, notes=args.notes)
    ev = json.loads(card_path.read_text())["evaluation"]
    print(f"shipped {args.ship}: victim return over {ev['episodes']} card episodes: learned "
          f"{ev['learned']['mean']:.1f}, uniform {ev['uniform']['mean']:.1f}, clean {ev['clean']['mean']:.1f}; "
          f"card {card_path}")
    return 0


def run_ship(args: argparse.Namespace) -> int:
    """``ship-attacker`` / ``ship-shield``: slimmed zip + card (with its evaluation) into the policies folder."""
    return _ship(args, args.name)


#: Per trained role: (train help, train description, ship help, ship description, a name for --name's help).
_COMMANDS = {
    "attacker": (
        "train (or resume) a learned attacker with PPO against a fixed victim and shield",
        "Train a learned (ATLA / SA-RL style) attacker with PPO in the arena's attacker role view; re-run the same "
        "command to resume.",
        "copy a trained attacker into policies/ with its card",
        "Slim a train-attacker run's model into policies/NAME.zip, evaluate it against the victim (learned vs clean "
        "vs uniform noise, seeded episodes), write NAME.json.",
        "attacker-ddpg-hopper-eps1",
    ),
    "shield": (
        "train (or resume) a learned shield with PPO against a fixed victim and attacker (pool)",
        "Train a shield with PPO in the arena's shield role view (it sees x~, never the truth; its action corrects "
        "x~ within eps) against a fixed attacker or a pool mix(NAME:WEIGHT,...); re-run the same command to resume.",
        "copy a trained shield into policies/ with its card",
        "Slim a train-shield run's model into policies/NAME.zip, evaluate it in front of the victim (learned vs "
        "passthrough, under the run's attacker and clean, seeded episodes), write NAME.json.",
        "shield-ddpg-hopper",
    ),
}


def register(subparsers: Any) -> None:
    """Add ``train-attacker``, ``ship-attacker``, ``train-shield`` and ``ship-shield`` to ``osrl-arena``."""
    for role, (train_help, train_text, ship_help, ship_text, example) in _COMMANDS.items():
        train = subparsers.add_parser(f"train-{role}", help=train_help, description=train_text)
        add_train_arguments(train, role)
        train.set_defaults(run=run_train)

        ship = subparsers.add_parser(f"ship-{role}", help=ship_help, description=ship_text)
        ship.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True,
                          help=f"a train-{role} run folder")
        ship.add_argument("--name", required=True, help=f"{role} name, e.g. {example}")
        _add_ship_options(ship)
        ship.set_defaults(run=run_ship, role=role)

    scan = subparsers.add_parser(
        "scan-attacker", help="the best-response recipe: a scan of PPO settings x seeds, the strongest snapshot shipped",
        description="Train best responses over learning rates x entropy bonuses x seeds (each an ordinary resumable "
        "run folder RUN/lr..-ent..-seed../, --workers at a time), judge every snapshot over --select-episodes seeded "
        "episodes acting on the policy's mean and sampling, write RUN/scan.json, and with --ship ship the snapshot "
        "with the lowest victim return, the scan on its card. Defaults are the recipe's (clip 0.4, linearly "
        "annealed lr, 1M steps, a snapshot every 250k, observations normalised, the batched role view of 16 rows with "
        "256-step rollouts, as the shipped best responses were trained); re-run to resume.")
    add_train_arguments(scan, "attacker", skip=_SCANNED, defaults=_SCAN_DEFAULTS)
    scan.add_argument("--learning-rates", type=float, nargs="+", default=[3e-4, 1e-3, 3e-3],
                      help="PPO learning rates scanned (default: 3e-4 1e-3 3e-3)")
    scan.add_argument("--ent-coefs", type=float, nargs="+", default=[0.0, 3e-4],
                      help="entropy bonuses scanned (default: 0 3e-4)")
    scan.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="seeds per setting (default: 0 1)")
    scan.add_argument("--workers", type=int, default=1,
                      help="candidates trained (and snapshots judged) at once, one process each (default: 1)")
    scan.add_argument("--select-episodes", type=int, default=50,
                      help="seeded episodes per snapshot and mode of the selection (default: 50)")
    scan.set_defaults(run=run_scan)
