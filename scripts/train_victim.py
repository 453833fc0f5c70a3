"""Train a victim (DDPG, SA-DDPG, TD3 or SAC) on a MuJoCo task; re-run the same command to resume.

    python scripts/train_victim.py --task Hopper-v5 --algo ddpg --timesteps 1000000 --run runs/victims/ddpg-hopper-s0

A thin wrapper of ``osrl-arena train-victim`` (the options live in ``osrl_arena/cli/victims.py``).
"""

from __future__ import annotations

import sys

from osrl_arena.cli.victims import build_train_parser, run_train


def main(argv: list[str] | None = None) -> int:
    args = build_train_parser(__doc__).parse_args(argv)
    try:
        return run_train(args)
    except ValueError as err:
        print(f"train-victim: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
