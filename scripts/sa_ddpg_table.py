"""SA_DDPG's own table, regenerated from a results store: clean return and the strongest of its five attacks.

    osrl-arena tournament experiments/sa_ddpg_table.toml --db runs/sa_ddpg_table.db
    python scripts/sa_ddpg_table.py --db runs/sa_ddpg_table.db --out docs/sa_ddpg_table.md

For each of the 15 released agents: the clean return and the return under each attack (random = ``uniform``,
critic = ``sa-critic``, MAD = ``mad``, RS = ``rs``, RS+MAD = ``rs-mad``), mean with a 95% bootstrap CI over
the cell's episodes, and the lowest mean of the five ("strongest attack", SA_DDPG's column), beside the figures
SA_DDPG's README publishes (on the v2 tasks, mujoco-py 1.5/2.0).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.io import load_episodes
from osrl_arena.leaderboard.paper_table import mean_ci

ATTACKS = {"uniform": "random", "sa-critic": "critic", "mad": "MAD", "rs": "RS", "rs-mad": "RS+MAD"}
KINDS = {"zhang2020-ddpg": "Vanilla DDPG", "zhang2020-sa-ddpg-sgld": "SA-DDPG (SGLD)", "zhang2020-sa-ddpg-convex": "SA-DDPG (convex)"}
TASKS = {  # arena task -> (SA_DDPG's name, its attack eps)
    "Ant": ("Ant-v2", "sa_ddpg/Ant-v5"),
    "Walker2d": ("Walker2d-v2", "Walker2d-v5"),
    "Hopper": ("Hopper-v2", "Hopper-v5"),
    "Reacher": ("Reacher-v2", "sa_ddpg/Reacher-v5"),
    "InvertedPendulum": ("InvertedPendulum-v2", "InvertedPendulum-v5"),
}
#: SA_DDPG's README (commit 85392da), "No attack" / "Strongest attack" per kind: Vanilla, SGLD, convex.
PUBLISHED = {
    "Ant": ((1487, 142), (2186, 2007), (2254, 1820)),
    "Walker2d": ((1870, 790), (3318, 1210), (4540, 1986)),
    "Hopper": ((3302, 606), (3068, 1609), (3128, 1202)),
    "Reacher": ((-4.37, -27.87), (-5.00, -12.10), (-5.24, -12.44)),
    "InvertedPendulum": ((1000, 92), (1000, 423), (1000, 1000)),
}


def _fmt(v: float) -> str:
    return f"{v:.2f}" if abs(v) < 100 else f"{v:.0f}"


def _cell(x: np.ndarray) -> str:
    lo, hi = mean_ci(x)
    return f"{_fmt(float(np.mean(x)))} [{_fmt(lo)}, {_fmt(hi)}]"


def table(df: pd.DataFrame) -> str:
    lines = [
        "| task | agent | clean (published) | " + " | ".join(ATTACKS.values()) + " | strongest (published) |",
        "|---|---|---:|" + "---:|" * len(ATTACKS) + "---:|",
    ]
    for short, (_, task) in TASKS.items():
        for k, (prefix, label) in enumerate(KINDS.items()):
            victim = f"{prefix}-{short.lower()}"
            rows = df[(df["task"] == task) & (df["victim"] == victim)]
            if rows.empty:
                continue
            clean = rows[rows["attacker"] == "none"]["return"].to_numpy()
            per = {a: rows[rows["attacker"] == a]["return"].to_numpy() for a in ATTACKS}
            have = {a: x for a, x in per.items() if len(x)}
            worst = min(have, key=lambda a: have[a].mean()) if have else None
            pub_clean, pub_worst = PUBLISHED[short][list(KINDS).index(prefix)]
            cells = [(_cell(per[a]) if len(per[a]) else "—") for a in ATTACKS]
            means = [x.mean() for x in have.values()]
            which = "all equal" if means and max(means) == min(means) else (ATTACKS[worst] if worst else "")
            strongest = f"**{_fmt(have[worst].mean())}** ({which}) ({pub_worst:g})" if worst else "—"
            lines.append(
                f"| {task} | {label} | {_cell(clean) if len(clean) else '—'} ({pub_clean:g}) | "
                + " | ".join(cells) + f" | {strongest} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", required=True, type=Path, help="the results store, or its CSV export")
    parser.add_argument("--tournament", default="sa_ddpg_table")
    parser.add_argument("--out", type=Path, help="write the Markdown table here (default: print)")
    args = parser.parse_args(argv)
    try:
        df = load_episodes(args.db)
    except ArenaError as err:
        print(f"sa_ddpg_table: error: {err}", file=sys.stderr)
        return 2
    df = df[df["tournament"] == args.tournament]
    if df.empty:
        print(f"sa_ddpg_table: error: no rows of tournament {args.tournament!r} in {args.db}", file=sys.stderr)
        return 2
    units = sorted(set(df["eps_unit"].fillna("raw")))
    eps = df.groupby("task")["eps"].first().to_dict()
    n = df.groupby(["task", "victim", "attacker"]).size()
    count = f"{n.min()}" if n.min() == n.max() else f"{n.min()}–{n.max()}"
    head = (
        f"Returns over {count} seeded episodes a cell (mean [95% bootstrap CI]), every step attacked, eps in "
        f"{' / '.join(units)} units at SA_DDPG's attack eps ({', '.join(f'{t} {e:g}' for t, e in eps.items())}). "
        "In parentheses: SA_DDPG's README (v2 tasks). Strongest: the lowest mean of the five attacks."
    )
    text = head + "\n\n" + table(df) + "\n"
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
