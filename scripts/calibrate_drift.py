"""Calibrate the drift shield (``osrl-drift``) for shipped victims and add the result to their dynamics cards.

    python scripts/calibrate_drift.py --victim zhang2020-ddpg-hopper --victim ddpg-invertedpendulum

For each victim, on clean closed-loop episodes: the anchor's j-step error scales, the CUSUM's drift and h, and
the anchor multiplier, for a 1% clean alarm rate of the drift tests (osrl_arena.shields.drift.calibrate_drift).
Only a new key under the card's ``calibration`` is written; the weights and every other field stay.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--victim", action="append", required=True, help="a victim with policies/dyn-<victim>-mlp.*")
    parser.add_argument("--preset", default="osrl-drift")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dry-run", action="store_true", help="print, do not write the cards")
    args = parser.parse_args(argv)

    import torch

    from osrl_arena.errors import ArenaError
    from osrl_arena.shields.presets import calibrate_drift_card

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    for victim in args.victim:
        start = time.perf_counter()
        try:
            cal = calibrate_drift_card(victim, args.preset, episodes=args.episodes, seed=args.seed, write=not args.dry_run)
        except (ArenaError, FileNotFoundError) as err:
            print(f"{victim}: {err}", file=sys.stderr)
            return 2
        summary = {k: v for k, v in cal.items() if k not in ("sigma", "beta_c")}
        print(f"{victim} ({time.perf_counter() - start:.0f} s): {json.dumps(summary)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
