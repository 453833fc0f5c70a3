"""Train a victim (DDPG, SA-DDPG, TD3 or SAC) on a MuJoCo task; re-run the same command to resume.

    python scripts/train_victim.py --task Hopper-v5 --algo ddpg --timesteps 1000000 --run runs/victims/ddpg-hopper-s0
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path

from osrl_arena.victims.training import VictimTrainConfig, train_victim


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="run folder (checkpoints, logs, best model)")
    for f in fields(VictimTrainConfig):
        default = f.default if f.default is not f.default_factory else None  # type: ignore[comparison-overlap]
        name = "--" + f.name.replace("_", "-")
        if f.name == "net_arch":
            parser.add_argument(name, type=int, nargs="+", default=[256, 256], help="hidden layer sizes")
        elif f.name == "task":
            parser.add_argument(name, required=True, help="Gymnasium task id, e.g. Hopper-v5")
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type).split(" ")[0], None)
            kind = kind or (float if f.name == "sa_eps" else type(default))
            parser.add_argument(name, type=kind, default=default, help=f"(default: {default})")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = vars(build_parser().parse_args(argv))
    run = args.pop("run")
    try:
        cfg = VictimTrainConfig(**args)
        final = train_victim(cfg, run)
    except ValueError as err:
        print(f"train-victim: {err}", file=sys.stderr)
        return 2
    print(f"done: {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
