"""The report's parts without a browser: short names, the summary table, label placement, Figure 5's rule, the
interactive figures' specs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from osrl_arena.leaderboard.names import abbreviate, defender_name, display_names, player_names, short_name
from osrl_arena.leaderboard.synthetic import synthetic_episodes
from osrl_arena.leaderboard.tables import build_leaderboard, summary_frame, summary_table


def test_short_names_are_card_names():
    assert short_name("learned:policies/br-zhang2020-sa-ddpg-convex-hopper-osrl-drift-projected-seed1.zip") == \
        "br-zhang2020-sa-ddpg-convex-hopper-osrl-drift-projected-seed1"
    assert short_name("runs/victims/x/model.zip") == "model" and short_name("osrl-drift") == "osrl-drift"
    assert defender_name("zhang2020-ddpg-hopper", "passthrough") == "zhang2020-ddpg-hopper"
    assert defender_name("zhang2020-ddpg-hopper", "learned:policies/shield-a.zip") == "zhang2020-ddpg-hopper + shield-a"
    cut = abbreviate("br-zhang2020-sa-ddpg-convex-hopper-osrl-drift-projected-seed1", 21)
    assert cut == "br-zhang20…cted-seed1" and len(cut) == 21
    assert abbreviate("rs", 21) == "rs"
    # Two zips of one stem in different folders would look alike: both keep their full ids.
    ids = ["learned:a/x.zip", "learned:b/x.zip", "learned:c/y.zip"]
    assert display_names(ids, map(short_name, ids)) == {"learned:a/x.zip": "learned:a/x.zip",
                                                        "learned:b/x.zip": "learned:b/x.zip", "learned:c/y.zip": "y"}


def _game(payoff: dict[str, dict[str, float]]) -> pd.DataFrame:
    """Episode rows (two a cell, ±0.01 around the mean) for one task, eps 1, victim ``v``: ``payoff[attacker][shield]``
    is the mean normalised return (clean return 100)."""
    rows = []
    for attacker, by_shield in payoff.items():
        for shield, mean in by_shield.items():
            clean = attacker == "none"
            for k, d in enumerate((-0.01, 0.01)):
                rows.append({"task": "T-v0", "victim": "v", "attacker": attacker, "shield": shield,
                             "eps": 0.0 if clean else 1.0, "attack_rate": 0.0 if clean else 1.0, "schedule": "bernoulli",
                             "episode": k, "seed": k, "return": 100 * (mean + d), "length": 10, "attacked_steps": 0,
                             "detections": 0})
    return pd.DataFrame(rows)


def test_summary_gives_each_defenders_worst_case_frontier_and_game():
    br = "learned:policies/br-v-b.zip"
    # passthrough: clean 1, worst 0.2 (under a); b: clean 0.9, worst 0.6 (under the learned br); c is dominated by b.
    df = _game({"none": {"passthrough": 1.0, "learned:policies/b.zip": 0.9, "c": 0.8},
                "a": {"passthrough": 0.2, "learned:policies/b.zip": 0.7, "c": 0.5},
                br: {"passthrough": 0.4, "learned:policies/b.zip": 0.6, "c": 0.55}})
    s = build_leaderboard(df, reps=50).sections[0]
    f = summary_frame(s)
    assert list(f.index) == ["learned:policies/b.zip", "c", "passthrough"]  # best worst case first
    assert f.loc["learned:policies/b.zip", "attacker"] == br and f.loc["passthrough", "attacker"] == "a"
    assert np.allclose(f["worst"], [0.6, 0.5, 0.2]) and np.allclose(f["clean"], [0.9, 0.8, 1.0])
    assert list(f["frontier"]) == [True, False, True] and list(f["worst_n"]) == [2, 2, 2]
    assert f.loc["learned:policies/b.zip", "weight"] == pytest.approx(1.0)  # b guarantees 0.6 against both
    names = player_names(df)
    t = summary_table(s, name=lambda p: names.get(p, p), failed_oracles={"learned:policies/b.zip"})
    assert t.title.startswith("T-v0, eps = 1: game value 0.60;")
    # card names; the worst case of the column whose own best responses all failed is marked
    assert t.rows[0][1:3] == ("b", "0.90") and t.rows[0][6] == "br-v-b \u2020"
    assert t.rows[2][6] == "a"
    plain = summary_table(s)
    assert plain.rows[0][1] == "learned:policies/b.zip" and plain.rows[0][6] == br  # full ids for the Markdown


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 16), st.floats(0.0, 40.0))
def test_placed_labels_never_overlap_each_other_or_a_point(seed, n, spread):
    from osrl_arena.leaderboard.report import overlaps, place_labels

    gen = np.random.default_rng(seed)
    area = (0.0, 0.0, 480.0, 400.0)
    points = np.array([240.0, 200.0]) + spread * gen.normal(size=(n, 2))  # a cluster, as on Hopper
    sizes = np.column_stack([gen.uniform(6, 16, n), np.full(n, 11.0)])
    centres = place_labels(points, sizes, area, marker=4.0, pad=1.5)
    boxes = [(c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2) for c, (w, h) in zip(centres, sizes)]
    for i, b in enumerate(boxes):
        assert area[0] <= b[0] and b[2] <= area[2] and area[1] <= b[1] and b[3] <= area[3]
        assert not any(overlaps(b, c) for c in boxes[i + 1:])
        assert not any(overlaps(b, (x - 4, y - 4, x + 4, y + 4)) for x, y in points)


def test_static_frontier_of_a_crowded_section_has_no_overlapping_labels():
    from osrl_arena.leaderboard.report import frontier_figure, overlaps

    df = synthetic_episodes(0, n_episodes=2, tasks=("InvertedPendulum-v5",), attack_rates=(1.0,))
    osrl = df[df["shield"] == "osrl"]
    df = pd.concat([df, *(osrl.assign(shield=f"s{k}", **{"return": osrl["return"] * (1 + 0.001 * k)}) for k in range(9))])
    s = build_leaderboard(df, reps=20).sections[0]
    fig, boxes = frontier_figure(s)
    width, height = fig.bbox.width, fig.bbox.height
    assert len(boxes) == 2 * 12  # a number and a legend entry per defender
    for i, b in enumerate(boxes):
        assert 0 <= b[0] < b[2] <= width and 0 <= b[1] < b[3] <= height
        assert not any(overlaps(b, c) for c in boxes[i + 1:]), b


def test_figure5_only_for_cells_with_three_attack_rates():
    from osrl_arena.leaderboard.report import figure5

    assert figure5(synthetic_episodes(0, n_episodes=2, attack_rates=(0.5, 1.0)), "Reacher-v5", reps=20) is None
    df = synthetic_episodes(0, n_episodes=2, tasks=("Reacher-v5",), attack_rates=(0.25, 0.5, 1.0))
    df = df[~((df["victim"] == "sa-ddpg") & (df["attack_rate"] == 0.5))]  # sa-ddpg: two rates, left out
    fig = figure5(df, "Reacher-v5", reps=20)
    panels = [ax for ax in fig.axes if ax.has_data()]
    assert len(panels) == 3 * 2  # eps 1.5, 2.5, 7.5 x defenders ddpg, ddpg+osrl
    assert all(len(ax.get_lines()) == 2 for ax in panels)  # the attackers fgsm and mad, as lines
    assert all(len(line.get_xdata()) == 4 for ax in panels for line in ax.get_lines())  # 0, 25, 50, 100 %


def test_interactive_specs_are_valid_vega_lite():
    from osrl_arena.leaderboard import interactive as V

    s = build_leaderboard(synthetic_episodes(0, n_episodes=2, attack_rates=(1.0,)), reps=20).sections[0]
    frontier = V.frontier_spec(s, validate=True)
    heatmap = V.heatmap_spec(s, validate=True)
    points = frontier["datasets"] if "datasets" in frontier else None
    values = next(iter(points.values())) if points else frontier["layer"][-1]["data"]["values"]
    assert {d["name"] for d in values} == {"ddpg", "sa-ddpg", "ddpg+osrl"}
    assert {"clean_ci", "worst_ci", "attacker", "clean_n", "worst_n"} <= set(values[0])
    assert "$schema" not in frontier and "$schema" not in heatmap
    assert "</" not in V.specs_script({"a": {"title": "</script><b>"}})[len('<script type="application/json" id="vl-specs">'):-len("</script>")]
