"""Learned best responses judged as oracles (osrl_arena.leaderboard.oracles) and the marks they leave in
scripts/worst_case_table.py, on a synthetic store whose cards are written here.

Answers by hand: against its own defence (vic-hopper + osrl-drift) ``br-good`` scores 20, under the strongest
fixed attack ``rs``'s 30: it beats it. ``br-weak`` (own defence: the bare vic-hopper) scores 70 where ``uniform``
already leaves 60: a failed oracle, though it is the strongest single attack on the shielded defence (10). A
mixture holding a learned attacker (5 against both) has no card: it is never judged, only counted in the worst
case."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pandas as pd
import pytest

from osrl_arena.leaderboard.oracles import attacker_card, failed_defenders, oracle_verdicts

REPO = Path(__file__).resolve().parents[1]

#: (victim, shield) -> attacker -> return (three equal episodes).
RETURNS = {
    ("vic-hopper", "passthrough"): {"none": 100, "uniform": 60, "rs": 65, "good": 80, "weak": 70, "mixed": 5},
    ("vic-hopper", "osrl-drift"): {"none": 95, "uniform": 90, "rs": 30, "good": 20, "weak": 10, "mixed": 5},
}


def _cards(folder: Path) -> dict[str, str]:
    ids = {}
    for name, shield, eps in (("good", "osrl-drift-v1", 0.1), ("weak", "passthrough-v1", 0.1)):
        (folder / f"br-{name}.json").write_text(json.dumps({
            "role": "attacker", "name": f"br-{name}", "victim": "vic-hopper", "shield": shield, "eps": eps,
            "eps_unit": "scale", "timesteps": 1000}))
        ids[name] = f"learned:{folder / f'br-{name}.zip'}"
    ids["mixed"] = f"mix({ids['good']}:0.5,rs:0.5)"
    return ids


def _rows(ids: dict[str, str]) -> pd.DataFrame:
    rows = []
    for (victim, shield), cells in RETURNS.items():
        for attacker, r in cells.items():
            for i in range(3):
                rows.append({"tournament": "t", "task": "Hopper-v5", "victim": victim, "shield": shield,
                             "shield_id": f"{shield}-v1", "attacker": ids.get(attacker, attacker), "eps": 0.1,
                             "eps_unit": "scale", "attack_rate": 1.0, "schedule": "bernoulli", "episode": i,
                             "seed": i, "return": float(r), "length": 10, "attacked_steps": 10,
                             "detections": 0, "detected_attacked": 0})
    return pd.DataFrame(rows)


def test_verdicts_compare_each_best_response_with_the_strongest_fixed_attack_on_its_own_defence(tmp_path):
    ids = _cards(tmp_path)
    v = oracle_verdicts(_rows(ids)).set_index("attacker")
    assert set(v.index) == {ids["good"], ids["weak"]}  # no card: the fixed and the mixed attackers
    good, weak = v.loc[ids["good"]], v.loc[ids["weak"]]
    assert (good.defender, good.own, good.fixed, good.fixed_mean, good.failed) == ("vic-hopper + osrl-drift", 20.0, "rs", 30.0, False)
    assert (weak.defender, weak.own, weak.fixed, weak.fixed_mean, weak.failed) == ("vic-hopper", 70.0, "uniform", 60.0, True)
    assert failed_defenders(oracle_verdicts(_rows(ids))) == {("Hopper-v5", 0.1, "vic-hopper"): True,
                                                             ("Hopper-v5", 0.1, "vic-hopper + osrl-drift"): False}


def test_a_tie_with_the_fixed_attack_is_a_failed_oracle(tmp_path):
    ids = _cards(tmp_path)
    df = _rows(ids)
    df.loc[(df["attacker"] == ids["good"]) & (df["shield"] == "osrl-drift"), "return"] = 30.0
    assert bool(oracle_verdicts(df).set_index("attacker").loc[ids["good"], "failed"])


def test_a_card_for_another_eps_or_a_missing_card_gives_no_verdict(tmp_path):
    ids = _cards(tmp_path)
    df = _rows(ids)
    df.loc[df["attacker"] == ids["good"], "eps"] = 0.3  # now good plays only at eps 0.3, where no fixed attack plays
    assert ids["good"] not in set(oracle_verdicts(df)["attacker"])
    (tmp_path / "br-weak.json").unlink()
    assert attacker_card(ids["weak"]) is None and oracle_verdicts(_rows(ids))["attacker"].tolist() == [ids["good"]]


def test_a_shipped_card_is_found_by_name_wherever_the_store_was_made():
    card = attacker_card("learned:/elsewhere/policies/br-zhang2020-ddpg-hopper-passthrough.zip")
    assert card is not None and card["victim"] == "zhang2020-ddpg-hopper" and card["shield"] == "passthrough-v1"


@pytest.mark.parametrize("failed", [True, False])
def test_worst_case_table_marks_the_rows_resting_on_a_failed_oracle(tmp_path, failed):
    ids = _cards(tmp_path)
    df = _rows(ids)
    if not failed:  # make br-weak a working oracle of the bare victim
        df.loc[(df["attacker"] == ids["weak"]) & (df["shield"] == "passthrough"), "return"] = 50.0
    path = tmp_path / "rows.csv"
    df.to_csv(path, index=False)
    out = tmp_path / "w.md"
    main = runpy.run_path(str(REPO / "scripts" / "worst_case_table.py"), run_name="not_main")["main"]
    assert main(["--db", str(path), "--out", str(out)]) == 0
    text = out.read_text()
    bare = next(line for line in text.splitlines() if line.startswith("| vic-hopper |"))
    shielded = next(line for line in text.splitlines() if line.startswith("| vic-hopper + osrl-drift |"))
    assert shielded.endswith("| beats: 20.0 < 30.0 (rs) |") and "(mix(" in shielded and "\u2020" not in shielded
    if failed:
        assert bare.endswith("| failed: 70.0 \u2265 60.0 (uniform) |") and ") \u2020 |" in bare
        assert "1 of 2 beat the strongest fixed attack against their own defence (and uniform" in text and "br-weak (70.0 against vic-hopper, uniform 60.0)" in text
        assert "Worst cases resting on failed oracles: vic-hopper." in text
    else:
        assert bare.endswith("| beats: 50.0 < 60.0 (uniform) |") and "\u2020" not in bare
        assert "2 of 2 beat" in text and "resting on failed oracles" not in text


def test_the_report_marks_the_columns_whose_own_best_responses_all_failed(tmp_path):
    from osrl_arena.leaderboard.report import failed_columns
    from osrl_arena.leaderboard.tables import build_leaderboard, summary_table

    ids = _cards(tmp_path)
    df = _rows(ids)
    board = build_leaderboard(df, reps=20)
    assert failed_columns(df, board) == {("Hopper-v5", 0.1): frozenset({"passthrough"})}  # one victim: shield columns
    by_defender = build_leaderboard(df, by="defender", reps=20)
    assert failed_columns(df, by_defender) == {("Hopper-v5", 0.1): frozenset({"vic-hopper"})}
    t = summary_table(board.sections[0], failed_oracles=failed_columns(df, board)[("Hopper-v5", 0.1)])
    marked = {row[1]: row[6].endswith("\u2020") for row in t.rows}
    assert marked == {"passthrough": True, "osrl-drift": False}


def test_a_best_response_its_card_has_no_better_than_noise_is_a_failed_oracle(tmp_path):
    ids = _cards(tmp_path)
    card_path = tmp_path / "br-good.json"
    card = json.loads(card_path.read_text())
    card["evaluation"] = {"beats_uniform": False}  # below rs in the rows, yet not below uniform on its card
    card_path.write_text(json.dumps(card))
    good = oracle_verdicts(_rows(ids)).set_index("attacker").loc[ids["good"]]
    assert good.own < good.fixed_mean and good.beats_uniform is False and bool(good.failed)
    card["evaluation"] = {"beats_uniform": True}
    card_path.write_text(json.dumps(card))
    assert not bool(oracle_verdicts(_rows(ids)).set_index("attacker").loc[ids["good"], "failed"])
