"""``osrl-arena train-dynamics``: fit the OSRL shield's transition models for a victim.

    osrl-arena train-dynamics --victim ddpg-hopper-s0 --kind all --episodes 100 --seed 0

writes ``policies/dyn-<victim>-<kind>.pt`` + ``.json`` for each kind (see :mod:`osrl_arena.dynamics.pipeline`).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from osrl_arena.dynamics.models import KINDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--victim", required=True,
                        help="victim name (osrl_arena.victims.load_victim), or random-<task> / constant-<task>")
    parser.add_argument("--kind", choices=(*KINDS, "all"), default="all", help="model kind (default: all)")
    parser.add_argument("--episodes", type=int, default=100, help="victim episodes (default: 100, the paper's)")
    parser.add_argument("--random-episodes", type=int, default=None, help="random-policy episodes (default: = --episodes)")
    parser.add_argument("--seed", type=int, default=0, help="seed of collection, split, training, calibration (default: 0)")
    parser.add_argument("--task", default=None, help="the victim's task, only if the victim does not tell")
    parser.add_argument("--out", default=None, help="artifact folder (default: $OSRL_ARENA_POLICIES or policies/)")
    parser.add_argument("--max-epochs", type=int, default=100, help="training epochs at most (default: 100)")
    parser.add_argument("--patience", type=int, default=10, help="early-stopping patience in epochs (default: 10)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256], help="hidden sizes (default: 256 256)")
    parser.add_argument("--members", type=int, default=5, help="ensemble size (default: 5)")
    parser.add_argument("--horizon", type=int, default=10, help="multistep rollout length (default: 10)")
    parser.add_argument("--calibration-episodes", type=int, default=20, help="clean episodes to calibrate beta (default: 20)")
    parser.add_argument("--detection-episodes", type=int, default=10, help="episodes per eps for TPR/FPR (default: 10)")
    parser.add_argument("--target-fpr", type=float, default=0.01, help="calibrated beta's clean FPR (default: 0.01)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorten episodes (smoke tests only)")


def run(args: argparse.Namespace, command: str | None = None) -> int:
    from osrl_arena.dynamics.pipeline import TrainDynamicsConfig, train_dynamics

    fields = {k: v for k, v in vars(args).items() if k not in ("run", "command")}
    fields["hidden"] = tuple(fields["hidden"])
    command = command or shlex.join(["osrl-arena", *sys.argv[1:]])
    cfg = TrainDynamicsConfig(**fields, command=command)
    for path in train_dynamics(cfg):
        print(path)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train-dynamics", help="fit the OSRL shield's dynamics models for a victim",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(run=run)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``scripts/train_dynamics.py``): same options, same errors as the subcommand."""
    import torch

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    parser = argparse.ArgumentParser(prog="train_dynamics.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    command = shlex.join(["python", "scripts/train_dynamics.py", *(sys.argv[1:] if argv is None else argv)])
    try:
        return run(args, command)
    except (ValueError, FileNotFoundError) as err:
        print(f"train-dynamics: error: {err}", file=sys.stderr)
        return 2
