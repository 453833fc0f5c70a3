"""Train a learned (ATLA / SA-RL style) attacker with PPO against a fixed victim; re-run to resume.

    python scripts/train_attacker.py --victim ddpg-invertedpendulum --eps 1.5 --timesteps 300000 \
        --run runs/attackers/ddpg-invertedpendulum-eps1.5 --ship attacker-ddpg-invertedpendulum-eps1.5

A thin wrapper of ``osrl-arena train-attacker`` (the options live in ``osrl_arena/cli/attacks.py``).
"""

from __future__ import annotations

import os
import sys

from osrl_arena.cli.attacks import build_train_parser, run_train


def main(argv: list[str] | None = None) -> int:
    import torch

    # One torch thread per process, as `osrl-arena` does: on 2 cores, batch-1 MLP calls are slower with more.
    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    args = build_train_parser(__doc__).parse_args(argv)
    try:
        return run_train(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"train-attacker: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
