"""Tests of osrl_arena.leaderboard: exact answers on tiny hand-made inputs, then smoke tests of the outputs."""

from __future__ import annotations

import argparse
import re
import sqlite3

import numpy as np
import pandas as pd
import pytest

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard import (
    attacker_damage,
    frontier,
    interval_estimates,
    leaderboard_text,
    load_episodes,
    matrix,
    normalised_returns,
    openskill_ratings,
    solve_zero_sum,
    worst_case,
)
from osrl_arena.cli import leaderboard as lb_cli
from osrl_arena.leaderboard.metrics import EPISODE_COLUMNS
from osrl_arena.leaderboard.synthetic import synthetic_episodes

TOL = 1e-9


def ep(task="T", victim="v", attacker="a", shield="s", eps=1.0, rate=1.0, ret=0.0, episode=0, **kw):
    """One episode row with every store column."""
    row = dict(task=task, victim=victim, attacker=attacker, shield=shield, eps=eps, attack_rate=rate,
               schedule="bernoulli", episode=episode, seed=episode, length=10, attacked_steps=0, detections=0)
    row["return"] = ret
    row.update(kw)
    return row


def frame(*rows) -> pd.DataFrame:
    return pd.DataFrame(list(rows))


# ----------------------------------------------------------------------------------------------------------
# The zero-sum game


def test_matching_pennies_value_half_and_even_mixes():
    value, x, y = solve_zero_sum([[1.0, 0.0], [0.0, 1.0]])
    assert value == pytest.approx(0.5, abs=TOL)
    np.testing.assert_allclose(x, [0.5, 0.5], atol=TOL)
    np.testing.assert_allclose(y, [0.5, 0.5], atol=TOL)


def test_rock_paper_scissors_uniform():
    # Shield's payoff: 1 win, 0.5 tie, 0 loss; rows attacker R, P, S; columns shield R, P, S.
    A = [[0.5, 1.0, 0.0], [0.0, 0.5, 1.0], [1.0, 0.0, 0.5]]
    value, x, y = solve_zero_sum(A)
    assert value == pytest.approx(0.5, abs=TOL)
    np.testing.assert_allclose(x, [1 / 3] * 3, atol=TOL)
    np.testing.assert_allclose(y, [1 / 3] * 3, atol=TOL)


def test_dominated_strategies_get_zero_weight():
    # Shield column 3 (0.1 always) is dominated by mixing 1 and 2; attacker row 3 (no attack: shield gets 1)
    # is dominated for the minimising attacker.
    A = [[1.0, 0.0, 0.1], [0.0, 1.0, 0.1], [1.0, 1.0, 1.0]]
    value, x, y = solve_zero_sum(A)
    assert value == pytest.approx(0.5, abs=TOL)
    np.testing.assert_allclose(x, [0.5, 0.5, 0.0], atol=TOL)
    np.testing.assert_allclose(y, [0.5, 0.5, 0.0], atol=TOL)


def test_saddle_point_is_pure():
    value, x, y = solve_zero_sum([[0.9, 0.4], [0.7, 0.3]])
    assert value == pytest.approx(0.7, abs=TOL)
    np.testing.assert_allclose(x, [0.0, 1.0], atol=TOL)
    np.testing.assert_allclose(y, [1.0, 0.0], atol=TOL)


def test_two_by_two_mixed_exact():
    # Shield: 0.8 - 0.6 y = 0.4 + 0.2 y -> y = 1/2; attacker: 0.6 - 0.4 x = 0.4 + 0.4 x -> x = 1/4; value 1/2.
    value, x, y = solve_zero_sum([[0.2, 0.8], [0.6, 0.4]])
    assert value == pytest.approx(0.5, abs=TOL)
    np.testing.assert_allclose(x, [0.25, 0.75], atol=TOL)
    np.testing.assert_allclose(y, [0.5, 0.5], atol=TOL)


def test_game_value_is_minimax_on_random_rectangular_matrices():
    gen = np.random.default_rng(3)
    for shape in [(4, 2), (2, 5), (6, 6)]:
        A = gen.random(shape)
        value, x, y = solve_zero_sum(A)
        assert x.sum() == pytest.approx(1) and y.sum() == pytest.approx(1)
        assert (A @ y).min() == pytest.approx(value, abs=1e-8)  # the shield's mix guarantees the value
        assert (x @ A).max() == pytest.approx(value, abs=1e-8)  # the attacker's mix holds it there


def test_game_on_dataframe_is_labelled_and_rejects_missing_cells():
    A = pd.DataFrame([[1.0, 0.0], [0.0, 1.0]], index=["fgsm", "mad"], columns=["osrl", "passthrough"])
    _, x, y = solve_zero_sum(A)
    assert list(x.index) == ["fgsm", "mad"] and list(y.index) == ["osrl", "passthrough"]
    A.iloc[0, 1] = np.nan
    with pytest.raises(ArenaError, match="missing"):
        solve_zero_sum(A)


def test_worst_case_and_damage_by_hand():
    A = pd.DataFrame([[0.9, 0.2], [0.5, 0.7]], index=["a", "b"], columns=["s", "t"])
    w = worst_case(A)
    assert list(w.index) == ["s", "t"]
    assert w.loc["s", "worst"] == pytest.approx(0.5) and w.loc["s", "attacker"] == "b"
    assert w.loc["t", "worst"] == pytest.approx(0.2) and w.loc["t", "attacker"] == "a"
    d = attacker_damage(A)
    assert list(d.index) == ["a", "b"]
    assert d.loc["a", "damage"] == pytest.approx(0.45) and d.loc["b", "damage"] == pytest.approx(0.4)
    A.loc["b", "t"] = np.nan  # a pair never played is skipped and counted
    assert attacker_damage(A).loc["b", "damage"] == pytest.approx(0.5)
    assert attacker_damage(A).loc["b", "shields"] == 1
    assert worst_case(A).loc["t", "attackers"] == 1


def test_frontier_by_hand():
    # clean row "none"; s: clean 1.0, worst 0.2; t: 0.9, 0.5; u: 0.8, 0.5 (dominated by t); v: no clean cell
    A = pd.DataFrame([[1.0, 0.9, 0.8, np.nan], [0.2, 0.5, 0.5, 0.4], [0.6, 0.7, 0.9, 0.3]],
                     index=["none", "a", "b"], columns=["s", "t", "u", "v"])
    A.columns.name = "shield"
    f = frontier(A)
    assert list(f.index) == ["s", "t", "u", "v"] and f.index.name == "shield"
    assert f.loc["t", "clean"] == pytest.approx(0.9) and f.loc["t", "worst"] == pytest.approx(0.5)
    assert f.loc["u", "attacker"] == "a" and f.loc["s", "attacker"] == "a"
    assert f["frontier"].tolist() == [True, True, False, False]
    A.loc["a", "u"] = 0.6  # now u trades clean for worst case: on the frontier too
    assert frontier(A)["frontier"].tolist() == [True, True, True, False]
    A.loc["a", "t"] = A.loc["a", "u"] = 0.2  # s equals t's worst case and beats its clean return
    assert frontier(A)["frontier"].tolist() == [True, False, False, False]
    with pytest.raises(ArenaError, match="no-attack row 'none'"):
        frontier(A.drop(index="none"))


# ----------------------------------------------------------------------------------------------------------
# Normalisation and matrices


def test_normalised_returns_by_hand():
    df = frame(
        ep(attacker="none", shield="passthrough", eps=0.0, rate=0.0, ret=100.0),
        ep(attacker="fgsm", shield="passthrough", eps=0.5, rate=0.0, ret=200.0),  # rate 0 is clean too
        ep(attacker="none", shield="osrl", eps=0.0, rate=0.0, ret=9999.0),  # shielded: not clean
        ep(attacker="fgsm", shield="passthrough", eps=0.5, rate=1.0, ret=75.0),
        ep(task="R", attacker="none", shield="passthrough", eps=0.0, rate=0.0, ret=-4.0),
        ep(task="R", attacker="fgsm", shield="passthrough", ret=-8.0),
        ep(task="R", attacker="fgsm", shield="osrl", ret=-2.0),
        ep(victim="w", attacker="fgsm", shield="passthrough", ret=42.0),  # no clean rows for (T, w)
    )
    before = df.copy()
    out = normalised_returns(df)
    pd.testing.assert_frame_equal(df, before)  # pure
    np.testing.assert_allclose(out["clean_return"].iloc[:4], 150.0)
    np.testing.assert_allclose(out["norm_return"].iloc[:4], [100 / 150, 200 / 150, 9999 / 150, 0.5])
    # Negative clean return: 1 + (r - c) / |c| keeps "more return is better".
    np.testing.assert_allclose(out["norm_return"].iloc[4:7], [1.0, 0.0, 1.5])
    assert out["norm_return"].iloc[7] == 42.0 and not out["normalised"].iloc[7]
    assert out["normalised"].iloc[:7].all()


def _matrix_frame() -> pd.DataFrame:
    return frame(
        ep(attacker="none", shield="passthrough", eps=0.0, rate=0.0, ret=10.0),
        ep(attacker="none", shield="osrl", eps=0.0, rate=0.0, ret=9.0),
        ep(attacker="fgsm", shield="passthrough", eps=1.0, rate=0.5, ret=6.0),
        ep(attacker="fgsm", shield="passthrough", eps=1.0, rate=1.0, ret=2.0),
        ep(attacker="fgsm", shield="passthrough", eps=1.0, rate=1.0, ret=4.0),
        ep(attacker="fgsm", shield="osrl", eps=1.0, rate=1.0, ret=8.0),
        ep(attacker="fgsm", shield="osrl", eps=2.0, rate=1.0, ret=1.0),  # other eps: not in the eps=1 matrix
        ep(attacker="mad", shield="osrl", eps=1.0, rate=1.0, ret=7.0),
        ep(victim="w", attacker="fgsm", shield="passthrough", eps=1.0, rate=1.0, ret=100.0),
        ep(victim="w", attacker="none", shield="passthrough", eps=0.0, rate=0.0, ret=100.0),
    )


def test_matrix_pools_episodes_over_rates_and_victims():
    A = matrix(_matrix_frame(), "T", 1.0, value="return")
    assert list(A.index) == ["none", "fgsm", "mad"] and list(A.columns) == ["passthrough", "osrl"]
    assert A.loc["none", "passthrough"] == pytest.approx(55.0)  # (10 + 100) / 2, any eps
    assert A.loc["fgsm", "passthrough"] == pytest.approx((6 + 2 + 4 + 100) / 4)  # every episode weighs the same
    assert A.loc["fgsm", "osrl"] == pytest.approx(8.0)
    assert np.isnan(A.loc["mad", "passthrough"])


def test_matrix_filters_victim_rate_and_labels_defenders():
    df = _matrix_frame()
    A = matrix(df, "T", 1.0, victim="v", value="return", attack_rate=1.0)
    assert A.loc["fgsm", "passthrough"] == pytest.approx(3.0)
    D = matrix(df, "T", 1.0, value="return", by="defender")
    assert list(D.columns) == ["v", "w", "v+osrl"]
    assert D.loc["fgsm", "w"] == pytest.approx(100.0)
    N = matrix(df, "T", 1.0, victim="v")  # normalised on the fly: clean return of (T, v) is 10
    assert N.loc["fgsm", "passthrough"] == pytest.approx(0.4)
    assert matrix(df, "T", 3.0).empty


# ----------------------------------------------------------------------------------------------------------
# Interval estimates


def test_interval_point_estimates_exact():
    est = interval_estimates([0.0, 1.0, 2.0, 10.0], rng=0, reps=200)
    assert est["mean"][0] == pytest.approx(3.25)
    assert est["iqm"][0] == pytest.approx(1.5)  # mean of the middle two


def test_intervals_contain_point_and_shrink_with_n():
    gen = np.random.default_rng(0)
    widths = {}
    for n in (20, 2000):
        est = interval_estimates(gen.normal(size=n), rng=1, reps=500)
        for key in ("mean", "iqm"):
            pt, lo, hi = est[key]
            assert lo <= pt <= hi
        widths[n] = est["mean"][2] - est["mean"][1]
    assert widths[2000] < widths[20] / 5  # ~ 1 / sqrt(n): 10x narrower expected


def test_intervals_are_seeded_and_degenerate_cases():
    x = np.arange(10.0)
    assert interval_estimates(x, 7, reps=300) == interval_estimates(x, np.random.default_rng(7), reps=300)
    assert interval_estimates([2.0, 2.0, 2.0], 0)["iqm"] == (2.0, 2.0, 2.0)
    pt, lo, hi = interval_estimates([5.0], 0)["mean"]
    assert pt == 5.0 and np.isnan(lo) and np.isnan(hi)
    with pytest.raises(ArenaError):
        interval_estimates([], 0)


# ----------------------------------------------------------------------------------------------------------
# Ratings


def test_openskill_ladder_by_hand():
    rows = [ep(attacker="weak", shield="good", ret=0.9, episode=i) for i in range(6)]
    rows += [ep(attacker="strong", shield="good", ret=0.1, episode=i) for i in range(6)]
    rows += [ep(attacker="none", shield="passthrough", eps=0.0, rate=0.0, ret=1.0)]  # not a match
    df = normalised_returns(frame(*rows))
    lad = openskill_ratings(df, rng=0)
    assert set(zip(lad["player"], lad["role"])) == {("weak", "attacker"), ("strong", "attacker"), ("good", "shield")}
    by = lad.set_index("player")
    assert by.loc["good", "matches"] == 12 and by.loc["good", "wins"] == 6
    assert by.loc["strong", "wins"] == 6 and by.loc["weak", "wins"] == 0
    assert by.loc["strong", "mu"] > by.loc["good", "mu"] > by.loc["weak", "mu"]
    assert lad.equals(openskill_ratings(df, rng=0))


# ----------------------------------------------------------------------------------------------------------
# Text, report, store, CLI


@pytest.fixture(scope="module")
def episodes() -> pd.DataFrame:
    return synthetic_episodes(0, n_episodes=2, attack_rates=(0.5, 1.0))


def test_leaderboard_text_fits_100_columns(episodes):
    text = leaderboard_text(episodes, reps=100)
    assert max(len(line) for line in text.splitlines()) <= 100
    assert "mixes attackers and shields on one scale" in text
    for title in ("InvertedPendulum-v5, eps = 0.3", "Reacher-v5, eps = 7.5", "Zero-sum game, exact LP: value",
                  "ranked by worst case", "Attackers ranked by damage", "IQM"):
        assert title in text
    assert leaderboard_text(episodes, "Reacher-v5", reps=100).count(" eps = ") == 3
    with pytest.raises(ArenaError, match="Did you mean Reacher-v5"):
        leaderboard_text(episodes, "Reacher")


def test_text_wraps_wide_matrices_into_blocks(episodes):
    df = episodes[episodes["task"] == "Reacher-v5"].copy()
    df["shield"] = np.where(df["shield"] == "osrl", "osrl-with-a-rather-long-shield-name", df["shield"])
    many = [df] + [df[df["shield"] != "passthrough"].assign(shield=f"shield-number-{k:02d}") for k in range(8)]
    text = leaderboard_text(pd.concat(many, ignore_index=True), by="shield", reps=50)
    assert max(len(line) for line in text.splitlines()) <= 100
    # 10 shield columns do not fit in one block: the matrix header repeats per block
    assert text.count("attacker \\ shield") > text.count("Mean normalised return, attacker x shield")


def test_report_is_written_and_self_contained(episodes, tmp_path):
    from osrl_arena.leaderboard.report import write_report

    md, page = write_report(episodes, tmp_path / "rep", reps=100)
    html, text = page.read_text(), md.read_text()
    scripts = re.findall(r"<script[^>]*>.*?</script>", html, flags=re.S)
    assert len(scripts) == 3  # the figures' specs (JSON), the Vega bundle, the call that draws them
    rest = re.sub(r"<script[^>]*>.*?</script>", "", html, flags=re.S)
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]*)"', rest)
    assert len(srcs) == 6  # the static frontier per (task, eps); no Figure 5: no cell has 3 attack rates
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    rest = re.sub(r'src="data:[^"]*"', "", rest)
    # Nothing is loaded from elsewhere: no URL, no stylesheet link; the only links go to the PNGs beside the page.
    assert "http" not in rest and "<link" not in rest and "url(" not in rest
    assert set(re.findall(r'href="([^"#][^"]*)"', rest)) == {f"figures/{p.name}" for p in (md.parent / "figures").glob("*.png")}
    assert not re.search(r"""\b(?:src|href)\s*=\s*["']?(?:https?:)?//""", scripts[1])  # the bundle fetches nothing either
    assert rest.count("<table") == 6 + 6 * 5 + 1  # the summaries, 5 tables per (task, eps), the ladder
    assert "mixes attackers and shields on one scale" in html and "mixes attackers and shields on one scale" in text
    for link in re.findall(r"\]\((figures/[^)]+)\)", text):
        assert (md.parent / link).is_file()
    assert len(list((md.parent / "figures").glob("frontier-*.png"))) == 6
    summary = pd.read_csv(md.parent / "summary.csv")
    assert len(summary) == 6 * 3 and set(summary["defender"]) == {"ddpg", "sa-ddpg", "ddpg+osrl"}


def _write_db(path, df, table="episodes"):
    con = sqlite3.connect(path)
    df.to_sql(table, con, index=False)
    con.close()


def test_load_episodes_roundtrip_and_errors(episodes, tmp_path):
    db = tmp_path / "r.db"
    _write_db(db, episodes)
    got = load_episodes(db)
    assert list(got.columns[: len(EPISODE_COLUMNS)]) == list(EPISODE_COLUMNS) and len(got) == len(episodes)

    missing = tmp_path / "nope.db"
    with pytest.raises(ArenaError, match="not found") as err:
        load_episodes(missing)
    assert "\n" not in str(err.value) and not missing.exists()  # nothing created at a mistyped path
    other = tmp_path / "other.db"
    _write_db(other, episodes, table="runs")
    with pytest.raises(ArenaError, match="no table 'episodes'"):
        load_episodes(other)
    junk = tmp_path / "junk.db"
    junk.write_text("not a database at all, just text" * 20)
    with pytest.raises(ArenaError, match="not a SQLite"):
        load_episodes(junk)
    thin = tmp_path / "thin.db"
    _write_db(thin, episodes.drop(columns=["detections"]))
    with pytest.raises(ArenaError, match="lacks columns detections"):
        load_episodes(thin)


def test_stores_join_and_an_episode_in_two_is_refused(episodes, tmp_path, capsys):
    """``--db`` repeats: the stores' rows join (a SQLite store and a CSV export alike), and an episode found in
    two of them (which would count twice) is refused in one line, exit code 2."""
    from osrl_arena.cli import main as cli_main
    from osrl_arena.leaderboard.io import load_stores

    reacher = episodes["task"] == "Reacher-v5"
    _write_db(tmp_path / "a.db", episodes[reacher])
    episodes[~reacher].to_csv(tmp_path / "b.csv.gz", index=False)
    joined = load_stores([tmp_path / "a.db", tmp_path / "b.csv.gz"])
    assert len(joined) == len(episodes) and set(joined["task"]) == set(episodes["task"])
    assert cli_main(["leaderboard", "--db", str(tmp_path / "a.db"), "--db", str(tmp_path / "b.csv.gz"), "--reps", "20"]) == 0
    assert "Reacher-v5, eps = 1.5" in capsys.readouterr().out
    episodes[reacher].head(3).to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(ArenaError, match=r"3 episodes are in more than one store.*a\.db' and '.*c\.csv'"):
        load_stores([tmp_path / "a.db", tmp_path / "c.csv"])
    assert cli_main(["leaderboard", "--db", str(tmp_path / "a.db"), "--db", str(tmp_path / "a.db")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "twice in" in err and "pass each store once" in err


def test_cli_subcommands(episodes, tmp_path, capsys):
    db = tmp_path / "r.db"
    _write_db(db, episodes)
    parser = argparse.ArgumentParser()
    lb_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["leaderboard", "--db", str(db), "--task", "Reacher-v5", "--reps", "50"])
    assert args.run(args) == 0
    assert "Reacher-v5, eps = 1.5" in capsys.readouterr().out
    args = parser.parse_args(["report", "--db", str(db), "--out", str(tmp_path / "o"), "--reps", "50", "--task", "Reacher-v5"])
    assert args.run(args) == 0
    assert (tmp_path / "o" / "leaderboard.html").is_file()
    args = parser.parse_args(["leaderboard", "--db", str(tmp_path / "missing.db")])
    with pytest.raises(ArenaError):
        args.run(args)
