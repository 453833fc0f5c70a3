"""osrl-arena psro: the loop plays, solves, trains a best response to the mixture, ships it, and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from osrl_arena.cli import main as cli_main
from osrl_arena.cli.psro import load_config
from osrl_arena.errors import ConfigError

CONFIG = """
name = "psro-test"
victim = "zhang2020-ddpg-invertedpendulum"
eps = 0.3
eps_unit = "scale"
shields = ["passthrough", "osrl-paper-v2"]
attackers = ["none", "uniform"]
episodes = 2
iterations = 1
max_episode_steps = 12
ship_episodes = 1
[train]
timesteps = 64
n_envs = 1
vec_env = "dummy"
n_steps = 32
batch_size = 32
n_epochs = 1
eval_every = 100000
checkpoint_every = 100000
eval_episodes = 1
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "psro.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("extra, message", [
    ("colour = 1\n", "colour: unknown field"),
    ("[train]\nvictim = 'x'\n", "train.victim: not a field the loop lets"),
    ("[train]\nlearning_rat = 0.1\n", "train.learning_rat: not a field"),
    ("[train]\ntimesteps = 0\n", "timesteps must be >= 1"),
])
def test_bad_configs_are_explained(tmp_path, extra, message):
    base = CONFIG.split("[train]")[0]
    with pytest.raises(ConfigError, match=message):
        load_config(_write(tmp_path, base + extra))
    with pytest.raises(ConfigError, match="list pure shields"):
        load_config(_write(tmp_path, base.replace('"passthrough", ', '"mix(passthrough:1)", ')))


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "experiments" / "psro").glob("*.toml")),
                         ids=lambda p: p.name)
def test_every_psro_experiment_config_loads(path):
    from osrl_arena.cli.psro import tournament_of

    cfg = load_config(path)
    assert cfg["iterations"] >= 1
    assert len(tournament_of(cfg, cfg["attackers"]).cells) == len(cfg["shields"]) * len(cfg["attackers"])  # artifacts exist


def test_loop_trains_ships_and_resumes(tmp_path, capsys):
    config, run = _write(tmp_path, CONFIG), tmp_path / "run"
    args = ["psro", str(config), "--run", str(run), "--workers", "1", "--no-progress"]
    assert cli_main(args) == 0
    games = json.loads((run / "games.json").read_text())
    assert [len(g["attackers"]) for g in games] == [2, 3]
    first = games[0]
    assert abs(sum(first["shield_mix"].values()) - 1) < 1e-9 and first["defence"].startswith("mix(")
    assert first["best_response"] == f"learned:{run / 'attackers' / 'psro-test-br0.zip'}"
    assert first["gain"] == pytest.approx(first["value"] - first["br_vs_mixture"])
    card = json.loads((run / "attackers" / "psro-test-br0.json").read_text())
    assert card["shield"] == first["defence"] and card["eps_unit"] == "scale" and card["role"] == "attacker"
    shipped = (run / "attackers" / "psro-test-br0.zip").stat().st_mtime_ns
    capsys.readouterr()
    assert cli_main(args) == 0  # resumed: nothing played or trained again, the same games
    err = capsys.readouterr().err
    assert "0 cells played" in err and "already shipped" in err
    assert json.loads((run / "games.json").read_text()) == games
    assert (run / "attackers" / "psro-test-br0.zip").stat().st_mtime_ns == shipped
    import runpy

    table = runpy.run_path(str(Path(__file__).parents[1] / "scripts" / "psro_table.py"), run_name="not_main")
    out = tmp_path / "psro.md"
    assert table["main"](["--config", str(config), "--db", str(run / "results.db"), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| 0 | 2 | " in text and "psro-test-br0" in text and "| 1 | 3 | " in text  # both games, from the rows
    assert f"{first['value']:.1f}" in text
    _write(tmp_path, CONFIG.replace("episodes = 2", "episodes = 3"))
    assert cli_main(args) == 2  # another config in the same run folder: refused in one line
    assert "another config (fields episodes differ)" in capsys.readouterr().err


def test_loop_trains_its_best_responses_in_the_batched_view(tmp_path):
    """``rows`` in [train]: each best response trains in the batched attacker view against the mixed defence,
    and its card records the view it trained in."""
    text = CONFIG.replace("n_steps = 32", "n_steps = 8\nrows = 4")
    config, run = _write(tmp_path, text), tmp_path / "run"
    assert cli_main(["psro", str(config), "--run", str(run), "--workers", "1", "--no-progress"]) == 0
    games = json.loads((run / "games.json").read_text())
    assert [len(g["attackers"]) for g in games] == [2, 3] and games[0]["defence"].startswith("mix(")
    card = json.loads((run / "attackers" / "psro-test-br0.json").read_text())
    assert card["shield"] == games[0]["defence"]
    assert card["hyperparameters"]["rows"] == 4 and card["hyperparameters"]["n_envs"] == 1
    assert card["timesteps"] >= 64
