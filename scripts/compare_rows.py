"""Compare the episode rows of a results store with a reference (e.g. a committed ``docs/data/*.csv.gz``).

Same seeds must give the same episodes: for every episode of the store that the reference also holds (same
task, victim, attacker, shield, eps, attack rate, schedule, seed), the return, length, attacked steps and
detections must be equal, the return to the last bit as written. Prints how many episodes were compared and
every one that differs; exit 1 if any does (or if the two share no episode), 0 otherwise.

    python scripts/compare_rows.py runs/paper.db docs/data/paper.csv.gz
"""

from __future__ import annotations

import argparse
import sys

from osrl_arena.leaderboard.io import load_episodes

KEY = ["task", "victim", "attacker", "shield", "eps", "eps_unit", "attack_rate", "schedule", "max_episode_steps", "seed"]
VALUES = ["return", "length", "attacked_steps", "detections", "detected_attacked", "terminated"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store", help="results store (SQLite) or CSV export to check")
    p.add_argument("reference", help="results store or CSV export to check against")
    p.add_argument("--show", type=int, default=20, help="differing episodes to print (default 20)")
    args = p.parse_args(argv)
    new, ref = load_episodes(args.store), load_episodes(args.reference)
    key = [k for k in KEY if k in new.columns and k in ref.columns]
    values = [v for v in VALUES if v in new.columns and v in ref.columns]
    both = new[key + values].merge(ref[key + values], on=key, suffixes=("", "_ref"))
    if both.empty:
        print(f"no episode of {args.store} is in {args.reference}", file=sys.stderr)
        return 1
    differs = (both[values].to_numpy() != both[[f"{v}_ref" for v in values]].to_numpy()).any(axis=1)
    print(f"{len(both)} episodes compared ({len(new)} in the store, {len(ref)} in the reference): "
          f"{int(differs.sum())} differ")
    if differs.any():
        cols = key + [c for v in values for c in (v, f"{v}_ref")]
        print(both.loc[differs, cols].head(args.show).to_string(index=False))
    return 1 if differs.any() else 0


if __name__ == "__main__":
    sys.exit(main())
