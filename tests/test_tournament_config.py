"""Malformed tournament configs fail before any episode, with one line naming the field, and exit code 2."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from osrl_arena.errors import ConfigError
from osrl_arena.tournament.config import load, parse

GOOD = {
    "name": "t",
    "episodes": 2,
    "block": [
        {
            "task": "InvertedPendulum-v5",
            "victims": ["ddpg-invertedpendulum"],
            "attackers": ["none", "uniform"],
            "shields": ["passthrough"],
            "eps": [0.3],
            "attack_rates": [0.0, 0.5],
        }
    ],
}


def _with(**block):
    data = {**GOOD, "block": [{**GOOD["block"][0], **block}]}
    return {k: v for k, v in data.items()}


def test_good_config_expands_and_collapses_clean_cells():
    t = parse(GOOD)
    keys = sorted((c.attacker, c.attack_rate) for c in t.cells)
    assert keys == [("none", 0.0), ("uniform", 0.5)]  # rate 0 and attacker none are one clean cell
    assert t.episode_seeds() == [0, 1]


def test_paper_eps_levels():
    t = parse(_with(eps="paper", attackers=["uniform"], attack_rates=[1.0]))
    assert sorted(c.eps for c in t.cells) == [0.3, 1.5, 5.0]


@pytest.mark.parametrize(
    "block,field",
    [
        (dict(attackers=["fgsm-critc"]), "block[0].attackers[0]"),
        (dict(eps=[-1.0]), "block[0].eps[0]"),
        (dict(eps=["big"]), "block[0].eps[0]"),
        (dict(victims=["ddpg-nonexistent"]), "block[0].victims"),
        (dict(shields=["osrl-papr"]), "block[0].shields"),
        (dict(task="Hoper-v5"), "block[0].task"),
        (dict(attack_rates=[1.5]), "block[0].attack_rates[0]"),
        (dict(schedules=["often"]), "block[0].schedules[0]"),
        (dict(attackers="uniform"), "block[0].attackers"),
        (dict(colour="red"), "block[0].colour"),
        (dict(victims=["ddpg-invertedpendulum"], shields=["passthrough"], defenders=[["a", "b"]]), "block[0].defenders"),
    ],
)
def test_malformed_block_names_the_field(block, field):
    with pytest.raises(ConfigError) as err:
        parse(_with(**block))
    assert str(err.value).startswith(field)


@pytest.mark.parametrize("data,field", [({**GOOD, "episodes": "ten"}, "episodes"), ({**GOOD, "episodes": 0}, "episodes"), ({"block": []}, "name")])
def test_malformed_top_level_names_the_field(data, field):
    with pytest.raises(ConfigError) as err:
        parse(data)
    assert str(err.value).startswith(field)


def test_cli_malformed_config_one_line_exit_2_and_no_db(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(textwrap.dedent("""
        name = "bad"
        [[block]]
        task = "InvertedPendulum-v5"
        victims = ["ddpg-invertedpendulum"]
        attackers = ["uniform"]
        shields = ["passthrough"]
        eps = [-0.5]
        attack_rates = [0.5]
    """))
    db = tmp_path / "r.db"
    proc = subprocess.run([sys.executable, "-m", "osrl_arena.cli", "tournament", str(cfg), "--db", str(db)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "block[0].eps[0]" in lines[0], proc.stderr
    assert not db.exists()


def test_presets_parse():
    for preset in ("quick", "paper"):
        t = load(preset=preset, check_artifacts=False)
        assert t.cells


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "experiments").glob("*.toml")), ids=lambda p: p.name)
def test_every_experiment_config_parses(path):
    """The committed drivers of experiments/ name victims that exist, for the tasks they were made for."""
    t = load(path)
    assert t.cells and t.episodes > 0


def test_eps_unit_is_a_coordinate_and_needs_the_victims_scale():
    t = parse(_with(victims=["zhang2020-ddpg-invertedpendulum"], eps_unit="scale"))
    assert {c.eps_unit for c in t.cells} == {"scale"} and all("unit=scale" in c.key for c in t.cells)
    assert {c.eps_unit for c in parse(GOOD).cells} == {"raw"}
    with pytest.raises(ConfigError, match=r"block\[0\].victims: eps_unit 'scale' needs .* obs_scale"):
        parse(_with(eps_unit="scale"))
    with pytest.raises(ConfigError, match=r"block\[0\].eps_unit: expected one of raw, scale"):
        parse(_with(eps_unit="std"))


@pytest.mark.parametrize(
    "block,field,why",
    [
        (dict(burst_length=float("nan")), "block[0].burst_length", "finite"),
        (dict(burst_length=float("inf")), "block[0].burst_length", "finite"),
        (dict(eps=[0.3, float("inf")]), "block[0].eps[1]", "finite"),
        (dict(eps=[float("nan")]), "block[0].eps[0]", "finite"),
        (dict(attack_rates=[float("nan")]), "block[0].attack_rates[0]", "in \\[0, 1\\]"),
        (dict(max_episode_steps=0), "block[0].max_episode_steps", ">= 1"),
        (dict(max_episode_steps=-5), "block[0].max_episode_steps", ">= 1"),
        (dict(max_episode_steps=2.5), "block[0].max_episode_steps", "integer"),
    ],
)
def test_values_that_cannot_be_played_or_stored_are_refused(block, field, why):
    """NaN burst lengths once attacked one step in 34 and repeated rows; inf eps wrote rows, then failed."""
    with pytest.raises(ConfigError, match=why) as err:
        parse(_with(**block))
    assert str(err.value).startswith(field)


@pytest.mark.parametrize(
    "top,field",
    [
        ({"seed": 10**14}, "seed"),  # episode seeds past 63 bits: OverflowError after playing, before
        ({"seed": -1}, "seed"),
        ({"episodes": 100_001}, "episodes"),  # would reuse the next seed's episode seeds
        ({"block": []}, "block"),  # an empty grid played nothing with exit 0
    ],
)
def test_seeds_episodes_and_empty_grids_are_refused(top, field):
    with pytest.raises(ConfigError) as err:
        parse({**GOOD, **top})
    assert str(err.value).startswith(field)


def test_the_largest_seed_still_fits_the_store():
    from osrl_arena.tournament.config import MAX_SEED, SEED_STRIDE

    top = (MAX_SEED - GOOD["episodes"]) // SEED_STRIDE
    assert max(parse({**GOOD, "seed": top}).episode_seeds()) <= MAX_SEED
    with pytest.raises(ConfigError, match="63 bits"):
        parse({**GOOD, "seed": top + 1})


def test_a_large_grid_is_announced_with_its_count():
    assert "2 cells x 100000 episodes = 200000 episodes" in parse({**GOOD, "episodes": 100_000}).size_warning()
    assert parse(GOOD).size_warning() is None
    big = parse(_with(eps=[0.1 * i for i in range(1, 11)], attack_rates=[0.1 * i for i in range(1, 11)]))
    assert big.size_warning() is None  # 101 cells x 2 episodes: ordinary


@pytest.mark.parametrize("make", ["garbage", "directory", "other-task"])
def test_learned_attacker_files_are_loaded_and_checked_before_any_row(make, tmp_path):
    from pathlib import Path

    if make == "garbage":
        path = tmp_path / "a.zip"
        path.write_bytes(b"PK\x03\x04 not really a zip")
    elif make == "directory":
        path = tmp_path / "dir.zip"
        path.mkdir()
    else:  # the Hopper attacker on an InvertedPendulum block
        path = Path(__file__).resolve().parents[1] / "policies" / "attacker-ddpg-hopper-eps0.03.zip"
    with pytest.raises(ConfigError) as err:
        parse(_with(attackers=[f"learned:{path}"], attack_rates=[1.0]))
    assert str(err.value).startswith("block[0].attackers[0]") and "\n" not in str(err.value)
    if make == "other-task":
        assert "InvertedPendulum" in str(err.value)
