"""docs/results.md: the shipped artifacts' measured figures, from their cards and the quick preset's rows.

    python scripts/results_tables.py --out docs/results.md

Nothing in the page is typed: the quick preset's attacker x defender matrix comes from its result rows
(``docs/data/quick.csv.gz``, ``osrl-arena export`` of ``osrl-arena tournament --preset quick``), the victims'
clean returns and the learned attackers' evaluations from their cards in ``policies/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from osrl_arena.artifacts import policies_dir
from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.io import load_episodes
from osrl_arena.leaderboard.metrics import matrix

REPO = Path(__file__).resolve().parents[1]
KINDS = {"vanilla": "zhang2020-ddpg-*", "sa-ddpg-convex": "zhang2020-sa-ddpg-convex-*", "sa-ddpg-sgld": "zhang2020-sa-ddpg-sgld-*"}


def _pm(stats: dict, digits: int = 1) -> str:
    return f"{stats['mean']:.{digits}f} ± {stats['std']:.{digits}f}".replace("-", "−")


def _cards(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json")) if not p.name.startswith("dyn-")]


def quick_section(rows_path: Path) -> list[str]:
    df = load_episodes(rows_path)
    out = []
    for (task, eps), cell in df.groupby(["task", "eps"]):
        m = matrix(df, task, eps, by="defender")
        rates = ", ".join(f"{r:g}" for r in sorted(set(cell["attack_rate"]) - {0.0}))
        out += [f"Mean normalised return (1 = the unattacked victim without a shield), {task}, eps {eps:g}, "
                f"attack rates {rates} pooled, {cell['episode'].nunique()} seeded episodes each:", "",
                "| attacker \\ defender | " + " | ".join(m.columns) + " |",
                "|---|" + "---:|" * len(m.columns)]
        out += [f"| {a} | " + " | ".join(f"{v:.2f}" for v in m.loc[a]) + " |" for a in m.index]
        out.append("")
    return out


def sa_ddpg_section(cards: list[dict]) -> list[str]:
    by_task: dict[str, dict[str, dict]] = {}
    for c in cards:
        if c.get("source") == "huanzhang12/SA_DDPG" and c.get("kind") in KINDS:
            suffix = c["name"].rsplit("-", 1)[1]
            by_task.setdefault(f"{c['task']} (`-{suffix}`)", {})[c["kind"]] = c
    out = ["| task | " + " | ".join(f"`{v}`" for v in KINDS.values()) + " |", "|---|" + "---:|" * len(KINDS)]
    for task, kinds in by_task.items():
        out.append(f"| {task} | " + " | ".join(_pm(kinds[k]["natural_return"]) if k in kinds else "—" for k in KINDS) + " |")
    return out


def _training(c: dict) -> str:
    h = c.get("hyperparameters") or {}
    algo = c["algo"].upper()
    if c["algo"].startswith("sa-"):
        unit = "feature stds" if h.get("sa_eps_unit") == "std" else "raw"
        algo += f" (κ = {h.get('kappa'):g}, eps {h.get('sa_eps'):g} {unit}, PGD-{h.get('pgd_steps')})"
    return f"{algo}, {c['timesteps'] // 1000}k steps"


def victims_section(cards: list[dict]) -> list[str]:
    out = ["| victim | task | training (the shipped checkpoint) | natural return |", "|---|---|---|---:|"]
    for c in cards:
        # Released agents have their own tables (sa_ddpg_section; docs/wocar_victims.md for WocaR-RL's).
        if c.get("role") is None and c.get("source") not in ("huanzhang12/SA_DDPG", "umd-huang-lab/WocaR-RL") and "natural_return" in c:
            out.append(f"| `{c['name']}` | {c['task']} | {_training(c)} | {_pm(c['natural_return'])} |")
    return out


def attackers_section(cards: list[dict]) -> list[str]:
    out = ["| attacker | method | victim | shield | eps | PPO steps | episodes | clean | uniform noise | learned |",
           "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for c in cards:
        if c.get("role") == "attacker" and "evaluation" in c:
            e = c["evaluation"]
            cells = [_pm(e[k]) if k in e else "—" for k in ("clean", "uniform", "learned")]
            unit = "" if c.get("eps_unit", "raw") == "raw" else f" ({c['eps_unit']})"
            method = "PA-AD" if c.get("method") == "paad" else "SA-RL"
            out.append(f"| `{c['name']}` | {method} | `{c['victim']}` | {c['shield']} | {c['eps']:g}{unit} | {c['timesteps']:,} | "
                       f"{e['episodes']} | " + " | ".join(cells) + " |")
    return out


def shields_section(cards: list[dict]) -> list[str]:
    out = ["| shield | victim | trained against | eps | PPO steps | episodes | passthrough: clean | passthrough: attacked "
           "| learned: clean | learned: attacked |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for c in cards:
        if c.get("role") == "shield" and "evaluation" in c:
            e = c["evaluation"]
            cells = [_pm(e[k]) for k in ("passthrough_clean", "passthrough", "learned_clean", "learned")]
            unit = "" if c.get("eps_unit", "raw") == "raw" else f" ({c['eps_unit']})"
            out.append(f"| `{c['name']}` | `{c['victim']}` | {c['attacker']} | {c['eps']:g}{unit} | {c['timesteps']:,} | "
                       f"{e['episodes']} | " + " | ".join(cells) + " |")
    return out


def render(rows_path: Path, folder: Path) -> str:
    cards = _cards(folder)
    lines = [
        "# Results: the shipped artifacts",
        "",
        "Generated by `python scripts/results_tables.py --out docs/results.md` from the cards in `policies/` and",
        "the quick preset's rows in [`data/quick.csv.gz`](data/quick.csv.gz); do not edit by hand. The other",
        "tables (Table 1, SA_DDPG's table, dynamics models) are listed in [README.md](README.md).",
        "",
        "## The main job: `osrl-arena tournament --preset quick`",
        "",
        *quick_section(rows_path),
        "The full leaderboard of these rows: `osrl-arena leaderboard --db docs/data/quick.csv.gz`.",
        "",
        "## SA_DDPG's released agents",
        "",
        "Clean return over the card's 50 seeded episodes (seeds 0–49) on the v5 task, mean ± std;",
        "`osrl-arena evaluate-victim NAME` reproduces it.",
        "",
        *sa_ddpg_section(cards),
        "",
        "## Victims trained here",
        "",
        "From the cards (how each checkpoint was chosen: the card's `notes`; the commands:",
        "[`experiments/README.md`](../experiments/README.md#victims-trained-here)). Natural return over 50 seeded",
        "episodes, mean ± std.",
        "",
        *victims_section(cards),
        "",
        "## Learned attackers",
        "",
        "PPO in the attacker role view (SA-RL: the policy outputs the perturbation; PA-AD: a direction in the",
        "victim's action space that a PGD actor follows), every step attackable, against the shield it was trained with (a",
        "`mix(...)` is a mixed defence: one member per episode); the victim's return over the seeded episodes,",
        "mean ± std, with no attack, under uniform noise in the same eps-ball, and under the learned attacker.",
        "`psro-*` are the best responses of a PSRO run ([psro.md](psro.md)).",
        "The small eps are chosen where noise barely hurts the victim, so that beating noise means something.",
        "",
        *attackers_section(cards),
        "",
        "## Learned shields",
        "",
        "PPO in the shield role view (it sees x~, never the truth, and corrects it within eps), against the attacker",
        "or pool it was trained with (`mix(...)`: one member per episode); the victim's return over the seeded",
        "episodes, mean ± std, behind `passthrough` and behind the learned shield, without attack and under that",
        "attacker. How it holds against every other attacker: [shield_plus_robust.md](shield_plus_robust.md).",
        "",
        *shields_section(cards),
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=Path, default=REPO / "docs" / "data" / "quick.csv.gz",
                        help="the quick preset's result store or its CSV export (default: docs/data/quick.csv.gz)")
    parser.add_argument("--policies", type=Path, default=policies_dir(), help="folder of the cards (default: policies/)")
    parser.add_argument("--out", type=Path, help="write the page here (default: print)")
    args = parser.parse_args(argv)
    try:
        text = render(args.rows, args.policies)
    except ArenaError as err:
        print(f"results_tables: {err}", file=sys.stderr)
        return 2
    if args.out:
        args.out.write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
