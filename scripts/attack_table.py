"""Per-cell mean return, std, episodes and realised attack rate of a results store, as a plain table.

    python scripts/attack_table.py runs/attacks_ip.db
"""

from __future__ import annotations

import argparse
import sys

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.io import load_episodes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("db", help="a results store (runs/X.db) or its CSV export (docs/data/X.csv.gz)")
    args = parser.parse_args(argv)
    try:
        df = load_episodes(args.db)
    except (ArenaError, FileNotFoundError) as err:
        print(f"attack_table: {err}", file=sys.stderr)
        return 2
    g = df.groupby(["task", "victim", "shield", "eps", "schedule", "attack_rate", "attacker"]).agg(
        mean=("return", "mean"), std=("return", "std"), n=("return", "size"),
        attacked=("attacked_steps", "sum"), detections=("detections", "sum"), steps=("length", "sum"),
        true_pos=("detected_attacked", "sum"),
    )
    g["attacked_rate"] = g.attacked / g.steps
    g["detections_rate"] = g.detections / g.steps  # the shield fired, attacked step or not
    g["tpr"] = g.true_pos / g.attacked.where(g.attacked > 0)  # attacked steps the shield caught
    print(g.drop(columns=["attacked", "detections", "steps", "true_pos"]).round(3).to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main())
