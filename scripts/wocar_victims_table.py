"""WocaR-PPO's released agents: the clean returns on their cards beside the figures the WocaR-RL README publishes.

    python scripts/import_wocar.py ../shared/external/WocaR-RL        # measures the cards (50 seeded episodes)
    python scripts/wocar_victims_table.py --out docs/wocar_victims.md

Each row is one card's ``natural_return`` (deterministic: the Gaussian mean, frozen ZFilter, seeds 0..49 of the
v5 task), mean with a 95% bootstrap CI over its episodes, beside the README's "Pretrained Models" no-attack
figure for the task (pretrained agent / paper's median, on the v2 tasks with mujoco-py and the original test
script: stochastic or deterministic as that script ran, ZFilter still updating).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from osrl_arena.artifacts import policies_dir
from osrl_arena.leaderboard.paper_table import mean_ci

VICTIMS = ("liang2022-wocar-ppo-hopper", "liang2022-wocar-ppo-walker2d", "liang2022-wocar-ppo-halfcheetah",
           "liang2022-wocar-ppo-mlp-halfcheetah", "liang2022-wocar-ppo-ant")
#: WocaR-RL's README (commit 2856174), "Pretrained Models", no attack: pretrained agent, paper's median.
PUBLISHED = {"Hopper": (3624, 3616), "Walker2d": (4132, 4156), "HalfCheetah": (6336, 6032), "Ant": (5465, 5596)}


def table(policies: Path) -> str:
    rows = [
        "| victim | task | policy | clean return (50 ep.), mean [95% CI] | min | README pretrained / median (v2) | ours / README |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in VICTIMS:
        card = json.loads((policies / f"{name}.json").read_text())
        nat = card["natural_return"]
        low, high = mean_ci(nat["returns"])
        base = card["task"].split("/")[-1].split("-")[0]
        pre, median = PUBLISHED[base]
        rows.append(
            f"| `{name}` | {card['task']} | {card['policy'].upper()} | {nat['mean']:.0f} [{low:.0f}, {high:.0f}] "
            f"| {min(nat['returns']):.0f} | {pre} / {median} | {nat['mean'] / pre:.2f} |"
        )
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, default=None, help="folder of the cards (default: policies/)")
    parser.add_argument("--out", type=Path, help="markdown file to write the table into, between its markers")
    args = parser.parse_args(argv)
    folder = args.policies or policies_dir()
    missing = [n for n in VICTIMS if not (folder / f"{n}.json").is_file()]
    if missing:
        print(f"no card for {', '.join(missing)} in {folder}: run scripts/import_wocar.py first", file=sys.stderr)
        return 2
    text = table(folder)
    if args.out is None:
        print(text, end="")
        return 0
    start, end = "<!-- table: scripts/wocar_victims_table.py -->\n", "<!-- end table -->\n"
    doc = args.out.read_text() if args.out.exists() else start + end
    if start not in doc or end not in doc:
        print(f"{args.out} lacks the markers {start.strip()} ... {end.strip()}", file=sys.stderr)
        return 2
    head, rest = doc.split(start, 1)
    args.out.write_text(head + start + text + end + rest.split(end, 1)[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
