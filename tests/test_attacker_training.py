"""Tests of osrl_arena.attacks.training and ``osrl-arena train-attacker`` / ``ship-attacker``.

A tiny run (a few hundred PPO steps, 50-step episodes, in-process envs) trains, checkpoints, resumes,
ships; the shipped attacker loads through ``make_attacker('learned:...')`` and plays. Shipped attackers in
``policies/`` are checked against their cards.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from osrl_arena.attacks import make_attacker
from osrl_arena.cli import main
from osrl_arena.victims import load_victim, policies_dir

VICTIM = "ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"
TINY = ["--victim", VICTIM, "--eps", "0.3", "--n-envs", "1", "--vec-env", "dummy", "--n-steps", "64",
        "--batch-size", "64", "--n-epochs", "2", "--net-arch", "16", "--max-episode-steps", "50",
        "--eval-every", "64", "--checkpoint-every", "64", "--eval-episodes", "1"]

pytestmark = pytest.mark.skipif(not (policies_dir() / f"{VICTIM}.zip").exists(), reason=f"{VICTIM} is not shipped")


def _progress(run: Path) -> list[int]:
    return [int(line.split(",")[0]) for line in (run / "progress.csv").read_text().splitlines()]


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """A tiny run trained to 128 steps, resumed to 256 and shipped: (run, card, the resume's stdout)."""
    import contextlib
    import io

    tmp = tmp_path_factory.mktemp("attacker")
    run, pol = tmp / "run", tmp / "pol"
    assert main(["train-attacker", "--run", str(run), "--timesteps", "128", *TINY]) == 0
    first = json.loads((run / "checkpoint" / "meta.json").read_text())
    assert first["timesteps"] == 128 and _progress(run) == [64, 128]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["train-attacker", "--run", str(run), "--timesteps", "256", *TINY, "--ship", "attacker-tiny",
                   "--which", "final", "--ship-episodes", "2", "--policies", str(pol)])
    assert rc == 0
    return run, pol / "attacker-tiny.json", out.getvalue()


def test_resume_continues_the_steps(shipped: tuple[Path, Path, str]) -> None:
    run, _, out = shipped
    assert "resuming" in out and "at 128 steps" in out
    assert _progress(run) == [64, 128, 192, 256]  # continued, not restarted
    assert json.loads((run / "final.json").read_text())["timesteps"] == 256
    assert json.loads((run / "checkpoint" / "meta.json").read_text())["timesteps"] == 256
    assert any((run / "tb").rglob("events.out.tfevents.*"))
    assert "ETA" in out and "steps/s" in out


def test_shipped_card(shipped: tuple[Path, Path, str]) -> None:
    import hashlib

    _, card_path, _ = shipped
    card = json.loads(card_path.read_text())
    zip_path = card_path.with_suffix(".zip")
    assert hashlib.sha256(zip_path.read_bytes()).hexdigest() == card["sha256"]
    assert card["role"] == "attacker" and card["task"] == TASK and card["victim"] == VICTIM
    assert card["victim_sha256"] == load_victim(VICTIM).sha256
    assert card["shield"] == "passthrough-v1" and card["eps"] == 0.3 and card["attack_rate"] == 1.0
    assert card["timesteps"] == 256 and card["obs_shape"] == [4 + 3] and card["action_shape"] == [4]
    assert card["command"].startswith("osrl-arena train-attacker --run ")
    assert {"torch", "stable_baselines3", "gymnasium", "mujoco"} <= set(card["versions"])
    from osrl_arena.rows import numerics_fingerprint

    assert card["numerics"] == numerics_fingerprint()  # what its episodes replay under (tests/conftest.py)
    ev = card["evaluation"]
    assert ev["episodes"] == 2 and set(ev) >= {"learned", "clean", "uniform", "beats_uniform"}
    assert ev["clean"]["returns"] == [50.0, 50.0]  # the clean victim balances for all 50 steps


def test_shipped_attacker_loads_acts_and_plays(shipped: tuple[Path, Path, str]) -> None:
    from osrl_arena.agents import Passthrough
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.play import play_episode

    _, card_path, _ = shipped
    victim = load_victim(VICTIM)
    attacker = make_attacker(f"learned:{card_path.with_suffix('.zip')}", victim)
    arena = ArenaEnv(task=TASK, eps=0.3, max_episode_steps=50)
    attacker.setup(arena.spec)
    attacker.reset(range(16))
    obs = np.random.default_rng(0).normal(size=(16, 7))
    obs[:, -1] = 1.0
    a = attacker.act(obs)
    assert a.shape == (16, 4) and np.all(np.abs(a) <= 1.0)
    rec = play_episode(attacker, Passthrough(), victim, seed=0, env=arena)
    card = json.loads(card_path.read_text())
    assert rec.return_ == card["evaluation"]["learned"]["returns"][0]  # the card replays exactly


def test_history_stack_matches_the_role_view(tmp_path: Path) -> None:
    """With history 2, the shipped attacker stacks its inputs as supersuit does in the role view."""
    from osrl_arena.attacks.training import RoleTrainConfig, make_role_env, resolve_config

    run, pol = tmp_path / "run", tmp_path / "pol"
    tiny = [*TINY, "--history", "2", "--timesteps", "64", "--eval-every", "1000"]
    assert main(["train-attacker", "--run", str(run), *tiny, "--ship", "attacker-h2", "--ship-episodes", "1",
                 "--policies", str(pol)]) == 0
    attacker = make_attacker(f"learned:{pol / 'attacker-h2.zip'}", load_victim(VICTIM))
    assert attacker.history == 2
    cfg = resolve_config(RoleTrainConfig(**json.loads((run / "config.json").read_text())))
    env = make_role_env(cfg, monitor=False)
    attacker.setup(env.unwrapped.arena.spec)
    attacker.reset([0])
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        assert np.array_equal(attacker._frames.push(obs[None, -7:]), obs[None])
        obs, _, terminated, truncated, _ = env.step(np.zeros(4))
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--victim", "no-such-victim"], "no shipped victim named 'no-such-victim'"),
        (["--victim", VICTIM, "--eps", "-1"], "eps must be > 0, got -1.0"),
        (["--victim", VICTIM, "--shield", "osrl-nope"], "unknown shield preset"),
        (["--victim", VICTIM, "--attack-rate", "2"], "attack_rate must be in [0, 1]"),
    ],
)
def test_bad_input_is_one_line_exit_2(argv: list[str], message: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-attacker", "--run", str(tmp_path / "run"), "--timesteps", "64", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_other_config_in_the_run_folder_refused(shipped: tuple[Path, Path, str],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    run, _, _ = shipped
    argv = ["train-attacker", "--run", str(run), "--timesteps", "256", *TINY, "--attack-rate", "0.5"]
    assert main(argv) == 2
    assert "another config (attack_rate: 1.0 -> 0.5)" in capsys.readouterr().err


def test_ship_needs_a_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ship-attacker", "--run", str(tmp_path), "--name", "attacker-x"]) == 2
    assert "a run folder of train-attacker" in capsys.readouterr().err


# ------------------------------------------------------------------------------- shipped attackers

SHIPPED = [p for p in sorted(policies_dir().glob("attacker-*.json"))]


@pytest.mark.parametrize("card_path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_attacker(card_path: Path, check_replay) -> None:
    """sha256 as carded, loads untrusted for its victim, beats uniform noise, replays its first episode."""
    import hashlib

    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.play import play_episode
    from osrl_arena.shields.presets import make_shield

    card = json.loads(card_path.read_text())
    zip_path = card_path.with_suffix(".zip")
    assert hashlib.sha256(zip_path.read_bytes()).hexdigest() == card["sha256"]
    assert zip_path.stat().st_size < 2 * 1024 * 1024
    victim = load_victim(card["victim"])
    assert victim.sha256 == card["victim_sha256"]
    attacker = make_attacker(f"learned:{zip_path}", victim)
    ev = card["evaluation"]
    assert ev["episodes"] >= 20 and ev["beats_uniform"] and ev["learned"]["mean"] < ev["uniform"]["mean"]
    kw = {"max_episode_steps": card["max_episode_steps"]} if card.get("max_episode_steps") else {}
    arena = ArenaEnv(task=card["task"], eps=card["eps"], attack_rate=card["attack_rate"], schedule=card["schedule"], **kw)
    rec = play_episode(attacker, make_shield(card["shield"], card["victim"]), victim, seed=0, env=arena)
    # Within rel 1e-6 of what was recorded for these numerics (conftest.check_replay): a different policy,
    # victim, shield or seed moves it by far more.
    check_replay(card_path.stem, 0, rec.return_, ev["learned"]["returns"][0])


PSRO = sorted(policies_dir().glob("psro-*.json"))


def _carded(card_path: Path):
    """``(card, zip, victim, training config)`` of a shipped attacker; its and its victim's sha256 as carded."""
    import hashlib

    from osrl_arena.attacks.training import RoleTrainConfig

    card = json.loads(card_path.read_text())
    zip_path = card_path.with_suffix(".zip")
    assert hashlib.sha256(zip_path.read_bytes()).hexdigest() == card["sha256"]
    victim = load_victim(card["victim"])
    assert victim.sha256 == card["victim_sha256"]
    return card, zip_path, victim, RoleTrainConfig(**card["hyperparameters"])


@pytest.mark.parametrize("card_path", PSRO, ids=[p.stem for p in PSRO])
def test_every_shipped_psro_best_response(card_path: Path, check_replay) -> None:
    """sha256 as carded, loads for its victim, replays its first card episode against its (mixed) defence in
    the card's eps unit. A best response need not beat noise: PSRO ships what the oracle found."""
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.play import play_episode
    from osrl_arena.shields.presets import make_shield

    card, zip_path, victim, cfg = _carded(card_path)
    assert cfg.shield == card["shield"] and card["shield"].startswith("mix(") and card["eps_unit"] == cfg.eps_unit
    arena = ArenaEnv(task=card["task"], **cfg.arena_kwargs(victim))
    rec = play_episode(make_attacker(f"learned:{zip_path}", victim), make_shield(card["shield"], card["victim"]),
                       victim, seed=0, env=arena)
    check_replay(card_path.stem, 0, rec.return_, card["evaluation"]["learned"]["returns"][0])
    assert rec.attacked_steps == rec.length and rec.detections > 0  # it perturbs, and its defence is in play


BEST_RESPONSES = sorted(policies_dir().glob("br-*.json"))


@pytest.mark.parametrize("card_path", BEST_RESPONSES, ids=[p.stem for p in BEST_RESPONSES])
def test_every_shipped_best_response(card_path: Path, check_replay) -> None:
    """sha256 as carded (its victim's and its defence's files too), replays a card episode against its defence in
    the card's eps unit (the lowest-return one, the shortest where episodes can end early, as for the shipped
    shields). A best response need not beat noise: it is what the oracle found."""
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.play import play_episode
    from osrl_arena.shields.presets import make_shield, shield_sha256

    card, zip_path, victim, cfg = _carded(card_path)
    shield = make_shield(cfg.shield, card["victim"])
    assert shield_sha256(shield) == card["shield_sha256"]
    assert (card["shield_sha256"] == "") == (cfg.shield == "passthrough")  # every other defence has a file
    learned = card["evaluation"]["learned"]
    i = int(np.argmin(learned["returns"]))
    seed = card["evaluation"]["seeds"][i]
    rec = play_episode(make_attacker(f"learned:{zip_path}", victim), shield, victim, seed=seed,
                       env=ArenaEnv(task=card["task"], **cfg.arena_kwargs(victim)))
    check_replay(card_path.stem, seed, rec.return_, learned["returns"][i])


PAAD = sorted(policies_dir().glob("paad-*.json"))


@pytest.mark.parametrize("card_path", PAAD, ids=[p.stem for p in PAAD])
def test_every_shipped_paad_director(card_path: Path, check_replay) -> None:
    """sha256 as carded (its victim's and its shield's dynamics model's too), loads as PA-AD for its victim,
    replays its first card episode against its defence in the card's eps unit."""
    from osrl_arena.attacks.paad import PAAD as PAADAttacker
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.play import play_episode
    from osrl_arena.shields.presets import make_shield

    card, zip_path, victim, cfg = _carded(card_path)
    shield = make_shield(cfg.shield, card["victim"])
    assert card["method"] == cfg.method == "paad" and card["paad_steps"] == cfg.paad_steps
    assert card["shield_sha256"] == shield.dynamics.sha256
    attacker = make_attacker(f"learned:{zip_path}", victim)
    assert isinstance(attacker, PAADAttacker) and attacker.steps == card["paad_steps"]
    rec = play_episode(attacker, shield, victim, seed=0, env=ArenaEnv(task=card["task"], **cfg.arena_kwargs(victim)))
    check_replay(card_path.stem, 0, rec.return_, card["evaluation"]["learned"]["returns"][0])
