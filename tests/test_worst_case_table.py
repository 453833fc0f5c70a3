"""scripts/worst_case_table.py against answers computed by hand on a tiny synthetic store.

What the "goal met on N of 5" headline rests on: each defender's worst case (the attacker with the lowest
mean), the rule "beats every undefended victim" (its worst case's CI lower bound strictly above each bare
victim's worst-case CI upper bound), and the goal counts per defence and per shield. Most cells are constant
(their bootstrap CI is the point itself), so every bound below is exact; one cell is {58, 64, 64}: mean 62,
and its percentile-bootstrap CI is [58, 64] (a resample of three 58s-or-64s has mean 58 with probability
1/27 = 3.7% > 2.5%, and 64 with 8/27); likewise {-14, -8, -8}: -10 [-14, -8].
"""

from __future__ import annotations

import runpy
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]

#: (task, eps, victim, shield, attacker) -> the returns of its three episodes.
RETURNS = {
    # Hopper: the shield in front of ddpg beats both bare victims; in front of sa its worst case's mean (62) is
    # above sa's bare 60 but its CI [58, 64] is not: no.
    ("Hopper-v5", 0.1, "vic-ddpg-hopper", "passthrough"): {"none": 100, "a1": 50, "a2": 40},
    ("Hopper-v5", 0.1, "vic-sa-hopper", "passthrough"): {"none": 90, "a1": 60, "a2": 70},
    ("Hopper-v5", 0.1, "vic-ddpg-hopper", "osrl-paper"): {"none": 95, "a1": 65, "a2": 75},
    ("Hopper-v5", 0.1, "vic-sa-hopper", "osrl-paper"): {"none": 85, "a1": (58, 64, 64), "a2": 70},
    # Reacher: in front of ddpg the worst case (-15) only equals sa's bare -15 (CIs touch: no); in front of sa, yes,
    # and its worst case is a2's -11 (the lowest mean), not a1's -10 [-14, -8] (the lowest lower bound).
    ("Reacher-v5", 1.0, "vic-ddpg-reacher", "passthrough"): {"none": -5, "a1": -20, "a2": -30},
    ("Reacher-v5", 1.0, "vic-sa-reacher", "passthrough"): {"none": -5, "a1": -15, "a2": -12},
    ("Reacher-v5", 1.0, "vic-ddpg-reacher", "osrl-paper"): {"none": -6, "a1": -15, "a2": -14},
    ("Reacher-v5", 1.0, "vic-sa-reacher", "osrl-paper"): {"none": -6, "a1": (-14, -8, -8), "a2": -11},
}


def _store(path: Path) -> Path:
    rows = []
    for (task, eps, victim, shield), cells in RETURNS.items():
        for attacker, returns in cells.items():
            returns = returns if isinstance(returns, tuple) else (returns,) * 3
            for i, r in enumerate(returns):
                rows.append({"tournament": "synthetic", "task": task, "victim": victim, "attacker": attacker,
                             "shield": shield, "eps": eps, "attack_rate": 1.0, "schedule": "bernoulli",
                             "eps_unit": "raw", "episode": i, "seed": i, "return": float(r), "length": 10,
                             "attacked_steps": 0 if attacker == "none" else 10, "detections": 1 if attacker == "none" else 5,
                             "detected_attacked": 0 if attacker == "none" else 5})
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def _table(tmp_path: Path) -> str:
    out = tmp_path / "w.md"
    main = runpy.run_path(str(REPO / "scripts" / "worst_case_table.py"), run_name="not_main")["main"]
    assert main(["--db", str(_store(tmp_path / "rows.csv")), "--out", str(out)]) == 0
    return out.read_text()


def test_worst_case_is_the_attacker_with_the_lowest_mean_and_its_cis_by_hand(tmp_path):
    text = _table(tmp_path)
    # Per defender: every cell, the worst case and the attacker that gives it, frontier (clean vs worst:
    # (100, 40) and (95, 65) are not dominated; (90, 60) and (85, 62) are, by (95, 65)), alarm rates
    # (clean: 1 alarm in 10 steps; under the worst attacker: 5 of 10 attacked steps).
    assert "| vic-ddpg-hopper | 100 [100, 100] | 50.0 [50.0, 50.0] | 40.0 [40.0, 40.0] | 40.0 [40.0, 40.0] (a2) | yes | — |" in text
    assert "| vic-sa-hopper | 90.0 [90.0, 90.0] | 60.0 [60.0, 60.0] | 70.0 [70.0, 70.0] | 60.0 [60.0, 60.0] (a1) |  | — |" in text
    assert ("| vic-ddpg-hopper + osrl-paper | 95.0 [95.0, 95.0] | 65.0 [65.0, 65.0] | 75.0 [75.0, 75.0] | "
            "65.0 [65.0, 65.0] (a1) | yes | 10.0% / 50.0% |") in text
    assert ("| vic-sa-hopper + osrl-paper | 85.0 [85.0, 85.0] | 62.0 [58.0, 64.0] | 70.0 [70.0, 70.0] | "
            "62.0 [58.0, 64.0] (a1) |  | 10.0% / 50.0% |") in text
    # The game: the ddpg + shield column dominates, a1 holds every defender to at most 65: a saddle point.
    assert ("Game value (mean return the defender can guarantee, mixing): 65.0; defender mix: "
            "vic-ddpg-hopper + osrl-paper 1.00; attacker mix: a1 1.00.") in text
    assert "| vic-sa-reacher + osrl-paper | -6.0 [-6.0, -6.0] | -10.0 [-14.0, -8.0] | -11.0 [-11.0, -11.0] | -11.0 [-11.0, -11.0] (a2) |" in text


def test_beats_means_cis_separated_strictly_and_the_goal_counts(tmp_path):
    text = _table(tmp_path)
    # Hopper: 65's CI [65, 65] is above 40's and 60's; sa + shield's [58, 64] reaches below 60: no.
    # Reacher: ddpg + shield's -15 [-15, -15] touches sa's bare -15 [-15, -15]: not separated, no;
    # sa + shield's -11 is above -15 and -30: yes.
    goal = text[text.index("## The goal"):text.index("## Findings")]
    assert "| defence | Hopper-v5 (eps 0.1) | Reacher-v5 (eps 1) | tasks |" in goal
    assert "| vic-ddpg + osrl-paper | yes | no | 1 of 2 |" in goal
    assert "| vic-sa + osrl-paper | no | yes | 1 of 2 |" in goal
    # Per shield, in front of either victim: met on both tasks.
    assert "| osrl-paper | yes | yes | 2 of 2 |" in goal
    assert len([line for line in goal.splitlines() if line.startswith("| vic-")]) == 2  # bare victims are no defence
    findings = text[text.index("## Findings"):]
    assert ("- Hopper-v5 (eps 0.1): the best worst case is vic-ddpg-hopper + osrl-paper's, 65.0 [65.0, 65.0] under a1; "
            "it beats the undefended vic-ddpg-hopper's 40.0 [40.0, 40.0], and beats the undefended vic-sa-hopper's "
            "60.0 [60.0, 60.0] (beats: 95% CIs separated).") in findings
    assert ("- Reacher-v5 (eps 1): the best worst case is vic-sa-reacher + osrl-paper's, -11.0 [-11.0, -11.0] under a2; "
            "it beats the undefended vic-ddpg-reacher's -30.0 [-30.0, -30.0], and beats the undefended "
            "vic-sa-reacher's -15.0 [-15.0, -15.0]") in findings
