"""Learned shields: ``osrl-arena train-shield`` / ``ship-shield``, ``make_shield("learned:...")``, attacker pools.

A tiny run (PPO in the shield role view against a pool ``mix(...)`` of attackers, 50-step episodes,
in-process envs) trains, resumes and ships; the shipped shield loads without unpickling, replays its card,
plays batched exactly as alone, and enters a tournament with its file's hash in the rows. Shipped shields in
``policies/`` are checked against their cards.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from osrl_arena.agents import Mixture, NoAttack
from osrl_arena.attacks import make_attacker
from osrl_arena.cli import build_parser, main
from osrl_arena.env import ArenaEnv
from osrl_arena.env.batch import play_batch
from osrl_arena.env.play import play_episode
from osrl_arena.errors import ArtifactError
from osrl_arena.rows import layout
from osrl_arena.shields import LearnedShield, make_shield, shield_sha256
from osrl_arena.victims import load_victim, policies_dir

VICTIM = "ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"
POOL = "mix(uniform:0.5,fgsm-critic:0.5)"
TINY = ["--victim", VICTIM, "--attacker", POOL, "--eps", "0.3", "--n-envs", "1", "--vec-env", "dummy",
        "--n-steps", "64", "--batch-size", "64", "--n-epochs", "2", "--net-arch", "16", "--max-episode-steps", "50",
        "--eval-every", "64", "--checkpoint-every", "64", "--eval-episodes", "1", "--history", "2", "--normalize"]
KW = dict(task=TASK, eps=0.3, max_episode_steps=50)

pytestmark = pytest.mark.skipif(not (policies_dir() / f"{VICTIM}.zip").exists(), reason=f"{VICTIM} is not shipped")


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """A tiny shield run trained to 64 steps, resumed to 128 and shipped: (run, card, the resume's stdout)."""
    tmp = tmp_path_factory.mktemp("shield")
    run, pol = tmp / "run", tmp / "pol"
    assert main(["train-shield", "--run", str(run), "--timesteps", "64", *TINY]) == 0
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["train-shield", "--run", str(run), "--timesteps", "128", *TINY, "--ship", "shield-tiny",
                   "--ship-episodes", "3", "--policies", str(pol)])
    assert rc == 0
    return run, pol / "shield-tiny.json", out.getvalue()


def test_the_run_resumes_and_its_card_says_what_it_was_trained_against(shipped: tuple[Path, Path, str]) -> None:
    run, card_path, out = shipped
    assert "resuming" in out and "at 64 steps" in out and "behind the learned shield" in out
    card = json.loads(card_path.read_text())
    assert hashlib.sha256(card_path.with_suffix(".zip").read_bytes()).hexdigest() == card["sha256"]
    assert card["role"] == "shield" and card["task"] == TASK and card["victim"] == VICTIM and card["history"] == 2
    assert card["attacker"] == POOL and card["attacker_sha256"] == "" and "shield" not in card and "method" not in card
    assert card["obs_shape"] == [2 * (2 * 4 + 1 + 1)] and card["action_shape"] == [4] and "obs_mean" in card
    ev = card["evaluation"]
    assert set(ev) >= {"learned", "passthrough", "learned_clean", "passthrough_clean", "beats_passthrough"}
    assert ev["passthrough_clean"]["returns"] == [50.0] * 3  # the clean victim balances for all 50 steps
    # The card's command is the train-shield command that made the run, and it parses as one.
    argv = shlex.split(card["command"])
    assert argv[:2] == ["osrl-arena", "train-shield"] and "--shield" not in argv and "--method" not in argv
    args = build_parser().parse_args(argv[1:])
    assert args.role == "shield" and args.attacker == POOL and args.history == 2


def test_the_shipped_shield_replays_its_card_and_plays_batched_as_alone(shipped: tuple[Path, Path, str]) -> None:
    _, card_path, _ = shipped
    card = json.loads(card_path.read_text())
    victim = load_victim(VICTIM)
    name = f"learned:{card_path.with_suffix('.zip')}"
    shield = make_shield(name, VICTIM)
    assert isinstance(shield, LearnedShield) and shield.history == 2 and shield_sha256(shield) == card["sha256"]
    seeds = list(range(3))
    batched = play_batch(make_attacker(POOL, victim), shield, victim, seeds, record_trajectory=True, **KW)
    assert [r.return_ for r in batched] == pytest.approx(card["evaluation"]["learned"]["returns"], rel=1e-6)
    for seed, rec in zip(seeds, batched):
        alone = play_episode(make_attacker(POOL, victim), make_shield(name, VICTIM), victim, seed=seed,
                             record_trajectory=True, **KW)
        assert rec.return_ == alone.return_
        np.testing.assert_array_equal(rec.trajectory["shielded_obs"], alone.trajectory["shielded_obs"])


def test_a_learned_shield_outputs_a_correction_within_eps_of_what_it_received(shipped: tuple[Path, Path, str]) -> None:
    _, card_path, _ = shipped
    shield = make_shield(f"learned:{card_path.with_suffix('.zip')}", VICTIM)
    arena = ArenaEnv(**KW)
    spec = arena.spec
    shield.setup(spec)
    shield.reset(range(16))
    obs = np.random.default_rng(0).normal(size=(16, spec.shield_obs_dim))
    out = shield.act(obs)
    x_tilde = spec.perturbed_obs(obs)
    assert out.shape == (16, 4) and np.all(np.abs(out - x_tilde) <= spec.eps + 1e-12)
    # The same transform as the shield role view's step: corrected_obs of the policy's own correction.
    shield.reset(range(16))
    a = shield.policy.act(np.concatenate([np.zeros_like(obs), obs], axis=1))
    np.testing.assert_array_equal(out, spec.corrected_obs(obs, a))
    arena.close()


def test_learned_shield_loading_refuses_what_is_not_a_shield(shipped: tuple[Path, Path, str], tmp_path: Path) -> None:
    _, card_path, _ = shipped
    with pytest.raises(ArtifactError, match="says role 'shield', but this one says 'victim'"):
        make_shield(f"learned:{policies_dir() / (VICTIM + '.zip')}", VICTIM)
    shield = make_shield(f"learned:{card_path.with_suffix('.zip')}", VICTIM)
    with pytest.raises(ArtifactError, match="a learned shield for Hopper-v5 maps observations"):
        shield.setup(ArenaEnv(task="Hopper-v5", eps=0.1).spec)
    tampered = tmp_path / "shield-tiny.zip"
    tampered.write_bytes(card_path.with_suffix(".zip").read_bytes() + b"x")
    (tmp_path / "shield-tiny.json").write_text(card_path.read_text())
    with pytest.raises(ArtifactError, match="modified, truncated or replaced"):
        make_shield(f"learned:{tampered}", VICTIM)


def test_a_tournament_plays_a_learned_shield_and_records_its_hash(shipped: tuple[Path, Path, str], tmp_path: Path) -> None:
    from osrl_arena.tournament import config as tconfig
    from osrl_arena.tournament.runner import cell_identity

    _, card_path, _ = shipped
    name = f"learned:{card_path.with_suffix('.zip')}"
    ids = cell_identity(VICTIM, "uniform", name)
    assert ids["shield_id"] == name and ids["shield_sha256"] == json.loads(card_path.read_text())["sha256"]
    mixed = cell_identity(VICTIM, "uniform", f"mix({name}:0.5,passthrough:0.5)")
    assert mixed["shield_sha256"] == f"learned:shield-tiny={ids['shield_sha256']};passthrough-v1="
    toml = tmp_path / "t.toml"
    head = 'name = "t"\nepisodes = 2\n[[block]]\n'
    toml.write_text(f'{head}task = "Hopper-v5"\nvictims = ["ddpg-hopper"]\nattackers = ["uniform"]\n'
                    f'shields = ["{name}"]\neps = [0.1]\nattack_rates = [1.0]\n')
    with pytest.raises(Exception, match="a learned shield for Hopper-v5"):
        tconfig.load(toml)
    db = tmp_path / "t.db"
    toml.write_text(f'{head}task = "{TASK}"\nvictims = ["{VICTIM}"]\nattackers = ["{POOL}"]\n'
                    f'shields = ["{name}", "passthrough"]\neps = [0.3]\nattack_rates = [1.0]\nmax_episode_steps = 50\n')
    assert main(["tournament", str(toml), "--db", str(db), "--workers", "1"]) == 0
    import sqlite3

    rows = sqlite3.connect(db).execute("SELECT shield, attacker, shield_sha256, return FROM episodes").fetchall()
    learned_rows = [r for r in rows if r[0] == name and r[1] == POOL]
    assert len(learned_rows) == 2 and all(r[2] == ids["shield_sha256"] for r in learned_rows)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--attacker", "shield-aware"], "white-box on a fixed shield"),
        (["--attacker", "mix(uniform:1,uniformm:1)"], "unknown attacker 'uniformm'"),
        (["--attacker", "mix(uniform)"], "needs a positive weight"),
    ],
)
def test_bad_shield_runs_are_one_line_exit_2(argv: list[str], message: str, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-shield", "--run", str(tmp_path / "run"), "--victim", VICTIM, "--timesteps", "64", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_a_run_is_shipped_by_its_own_role_command(shipped: tuple[Path, Path, str], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    run, _, _ = shipped
    assert main(["ship-attacker", "--run", str(run), "--name", "x", "--policies", str(tmp_path)]) == 2
    assert "holds a shield run; ship it with `osrl-arena ship-shield`" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------- attacker pools


def test_an_attacker_pool_plays_each_episode_as_its_member_alone() -> None:
    victim = load_victim(VICTIM)
    names = ["uniform", "fgsm-critic", "none"]
    spec = "mix(uniform:0.4,fgsm-critic:0.3,none:0.3)"
    pool = make_attacker(spec, victim)
    assert isinstance(pool, Mixture) and pool.role == "attacker" and pool.name == spec
    seeds = list(range(12))
    batched = play_batch(pool, make_shield("passthrough", VICTIM), victim, seeds, record_trajectory=True, **KW)
    rows, _ = layout(seeds)
    chosen = pool.chosen[rows]
    assert len(set(chosen.tolist())) == 3
    for seed, rec, j in zip(seeds, batched, chosen):
        alone = play_episode(make_attacker(names[j], victim), make_shield("passthrough", VICTIM), victim, seed=seed,
                             record_trajectory=True, **KW)
        assert rec.return_ == alone.return_ and rec.attacked_steps == alone.attacked_steps
        np.testing.assert_array_equal(rec.trajectory["perturbed_obs"], alone.trajectory["perturbed_obs"])


def test_a_pool_gets_the_shield_its_shield_aware_members_adapt_to() -> None:
    from osrl_arena.attacks.registry import make_opponents, needs_shield

    victim = load_victim(VICTIM)
    spec = ArenaEnv(**KW).spec
    assert needs_shield("mix(shield-aware:1,uniform:1)") and not needs_shield("mix(rs:1,uniform:1)")
    pool, shield = make_opponents("mix(shield-aware:1,uniform:1)", "osrl-paper-v2", victim, VICTIM, spec)
    assert pool.members[0].shield is shield
    with pytest.raises(ValueError, match="takes only shield="):
        make_attacker("mix(uniform:1)", victim, steps=3)
    with pytest.raises(ValueError, match="must all play one role"):
        Mixture([NoAttack(), make_shield("passthrough", VICTIM)], [1, 1])


# ---------------------------------------------------------------------------------- shipped shields

SHIPPED = sorted(policies_dir().glob("shield-*.json"))


@pytest.mark.parametrize("card_path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_shield(card_path: Path, check_replay) -> None:
    """sha256 as carded (its victim's too), loads as a LearnedShield, replays a card episode under its training
    attacker in the card's eps unit (the lowest-return one: the shortest to replay under a pool of gradient attacks)."""
    from osrl_arena.attacks.registry import calibrate_timed
    from osrl_arena.attacks.training import RoleTrainConfig

    card = json.loads(card_path.read_text())
    zip_path = card_path.with_suffix(".zip")
    assert hashlib.sha256(zip_path.read_bytes()).hexdigest() == card["sha256"]
    victim = load_victim(card["victim"])
    assert victim.sha256 == card["victim_sha256"] and card["role"] == "shield"
    cfg = RoleTrainConfig(**card["hyperparameters"])
    shield = make_shield(f"learned:{zip_path}", card["victim"])
    arena = ArenaEnv(task=card["task"], **cfg.arena_kwargs(victim))
    attacker = make_attacker(card["attacker"], victim)
    attacker.setup(arena.spec)
    calibrate_timed(attacker, victim, arena.spec)
    learned = card["evaluation"]["learned"]
    i = int(np.argmin(learned["returns"]))
    seed = card["evaluation"]["seeds"][i]
    rec = play_episode(attacker, shield, victim, seed=seed, env=arena)
    check_replay(card_path.stem, seed, rec.return_, learned["returns"][i])


# ------------------------------------------------------------------- its own shield-aware attacker


def test_shield_aware_on_a_learned_shield_optimises_through_the_shields_exact_input(
        shipped: tuple[Path, Path, str]) -> None:
    """The attacker rebuilds the shield's stacked input from the infos alone; with its x~ filled in, that is
    what the shield's policy receives, and the objective's view of the victim's input is the shield's output."""
    import torch

    from osrl_arena.attacks.through_shield import ThroughShield

    _, card_path, _ = shipped
    victim = load_victim(VICTIM)
    shield = make_shield(f"learned:{card_path.with_suffix('.zip')}", VICTIM)
    attacker = make_attacker("shield-aware", victim, shield=shield)
    assert isinstance(attacker, ThroughShield) and attacker.name == "shield-aware"
    drift = make_attacker("drift-aware", victim, shield=shield)  # no test to stay inside: the same attack
    assert isinstance(drift, ThroughShield) and drift.name == "drift-aware"
    with pytest.raises(ValueError, match=r"\['margin'\] apply only to an OSRL shield's tests"):
        make_attacker("shield-aware", victim, shield=shield, margin=0.1)
    seen: list[np.ndarray] = []
    act = shield.policy.act
    shield.policy.act = lambda x: (seen.append(np.array(x)), act(x))[1]
    contexts: list[np.ndarray] = []
    attacker_act = attacker.act
    attacker.act = lambda obs: (attacker_act(obs), contexts.append(attacker._context.copy()))[0]
    rec = play_episode(attacker, shield, victim, seed=4, record_trajectory=True, **KW)
    assert rec.length > 3 and len(seen) == len(contexts) == rec.length
    slot = slice(10, 14)  # history 2 of D = 10: the current frame's x~
    for t, (ctx, inp) in enumerate(zip(contexts, seen)):
        filled = ctx.copy()
        filled[:, slot] = rec.trajectory["perturbed_obs"][t]
        np.testing.assert_array_equal(filled, inp)
    # The objective's shielded view is the shield's own output for that input (float32 arithmetic).
    obj = attacker._objective()
    obj.context = torch.as_tensor(contexts[2], dtype=torch.float32)
    xt = torch.as_tensor(rec.trajectory["perturbed_obs"][2][None], dtype=torch.float32)
    np.testing.assert_allclose(obj.perceived(xt, None).numpy()[0], rec.trajectory["shielded_obs"][2], atol=1e-5)


def test_shield_aware_on_a_learned_shield_plays_batched_as_alone(shipped: tuple[Path, Path, str]) -> None:
    _, card_path, _ = shipped
    victim = load_victim(VICTIM)
    name = f"learned:{card_path.with_suffix('.zip')}"

    def pair():
        shield = make_shield(name, VICTIM)
        return make_attacker("shield-aware", victim, shield=shield), shield

    batched = play_batch(*pair(), victim, [0, 1, 2], **KW)
    for seed, rec in zip([0, 1, 2], batched):
        assert play_episode(*pair(), victim, seed=seed, **KW).return_ == rec.return_
