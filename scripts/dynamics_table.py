"""The shipped dynamics models' held-out errors, from their cards (policies/dyn-*.json), as a Markdown table.

    python scripts/dynamics_table.py --out docs/dynamics.md

Per model: the 1- and 10-step open-loop RMSE over all features in raw units, and, for a victim whose card has a
fixed per-feature scale (SA_DDPG's agents), the mean and 99th percentile over predictions of the L-inf error in
those units (``max_i |err_i| / scale_i``), which is what the OSRL shield compares with beta = eps/2 in the
paper's units; and the calibrated shield's clean false-alarm rate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from osrl_arena.artifacts import policies_dir


def rows(folder: Path) -> list[str]:
    out = [
        "| model | task | transitions | RMSE 1 / 10 steps (raw) | L-inf 1-step mean / p99 (scale units) | "
        "L-inf 10-step mean / p99 (scale units) | calibrated FPR |",
        "|---|---|---:|---|---|---|---:|",
    ]
    for card_path in sorted(folder.glob("dyn-*.json")):
        card = json.loads(card_path.read_text())
        r = card.get("rmse_test", {})
        h1, h10 = r.get("h1", {}), r.get("h10", {})
        units = [h.get("in_units") for h in (h1, h10)]
        scaled = [f"{u['linf_mean']:.3f} / {u['linf_p99']:.3f}" if u else "—" for u in units]
        cal = next(iter((card.get("calibration") or {}).values()), {})
        fpr = f"{cal['achieved_fpr']:.3f}" if "achieved_fpr" in cal else "—"
        n = ((card.get("data") or {}).get("all") or {}).get("transitions", "—")
        out.append(
            f"| `{card_path.stem}` | {card.get('task')} | {n} | {h1.get('overall', float('nan')):.4g} / "
            f"{h10.get('overall', float('nan')):.4g} | {scaled[0]} | {scaled[1]} | {fpr} |"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, default=policies_dir(), help="folder of the cards (default: policies/)")
    parser.add_argument("--out", type=Path, help="write the table here (default: print)")
    args = parser.parse_args(argv)
    head = ("Held-out errors of the shipped dynamics models (test split: 10% of 100 victim + 100 random episodes), "
            "from their cards; `python scripts/dynamics_table.py --out docs/dynamics.md`.\n\n")
    text = head + "\n".join(rows(args.policies)) + "\n"
    if args.out:
        args.out.write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
