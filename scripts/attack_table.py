"""Per-cell mean return, std, episodes and realised attack rate of a results store, as a plain table.

    python scripts/attack_table.py runs/attacks_ip.db
"""

from __future__ import annotations

import sys

from osrl_arena.leaderboard.io import load_episodes


def main() -> None:
    df = load_episodes(sys.argv[1])
    g = df.groupby(["task", "victim", "shield", "eps", "schedule", "attack_rate", "attacker"]).agg(
        mean=("return", "mean"), std=("return", "std"), n=("return", "size"),
        attacked=("attacked_steps", "sum"), detections=("detections", "sum"), steps=("length", "sum"),
        true_pos=("detected_attacked", "sum"),
    )
    g["attacked_rate"] = g.attacked / g.steps
    g["detections_rate"] = g.detections / g.steps  # the shield fired, attacked step or not
    g["tpr"] = g.true_pos / g.attacked.where(g.attacked > 0)  # attacked steps the shield caught
    print(g.drop(columns=["attacked", "detections", "steps", "true_pos"]).round(3).to_string())


if __name__ == "__main__":
    main()
