"""Tests of PA-AD (osrl_arena.attacks.paad): the actor's objective, its push toward a direction, the director
view, and a tiny director trained, shipped and played through ``make_attacker("learned:...")``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from osrl_arena.attacks import make_attacker
from osrl_arena.cli import main
from osrl_arena.env import ArenaEnv
from osrl_arena.errors import ArenaError, ConfigError
from osrl_arena.victims import load_victim, policies_dir

VICTIM = "ddpg-invertedpendulum"
TASK = "InvertedPendulum-v5"
TINY = ["--victim", VICTIM, "--eps", "0.3", "--method", "paad", "--paad-steps", "2", "--n-envs", "1",
        "--vec-env", "dummy", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "2", "--net-arch", "16",
        "--max-episode-steps", "50", "--eval-every", "64", "--checkpoint-every", "64", "--eval-episodes", "1"]

pytestmark = pytest.mark.skipif(
    not (policies_dir() / f"{VICTIM}.zip").exists() or not (policies_dir() / "ddpg-hopper.zip").exists(),
    reason="the DDPG victims are not shipped",
)


def _actor(victim_name: str, task: str, eps: float, steps: int = 10):
    from osrl_arena.attacks.paad import PAAD

    victim = load_victim(victim_name)
    arena = ArenaEnv(task=task, eps=eps)
    actor = PAAD(victim, steps=steps)
    actor.setup(arena.spec)
    return victim, arena, actor


def _states(arena: ArenaEnv, n: int, seed: int = 0) -> np.ndarray:
    """Attacker observations of ``n`` states of uniform-random play, every step attackable."""
    rng = np.random.default_rng(seed)
    env = arena.task_env
    x, _ = env.reset(seed=seed)
    rows = []
    for _ in range(n):
        rows.append(np.r_[x, 0.0, 1.0, 1.0])
        x, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if terminated or truncated:
            x, _ = env.reset()
    return np.array(rows)


def test_objective_is_cosine_plus_norm_of_the_action_change() -> None:
    victim, arena, actor = _actor("ddpg-hopper", "Hopper-v5", 0.05)
    obs = _states(arena, 16)
    x = obs[:, :11]
    rng = np.random.default_rng(1)
    a, d = rng.uniform(-1, 1, (16, 11)), rng.uniform(-1, 1, (16, 3))
    obj = actor._objective()
    j, _ = obj.evaluate(x, a, obj.directed(x, d, None), grad=False)
    with torch.no_grad():
        act = victim.actor(torch.as_tensor(x + 0.05 * a, dtype=torch.float32)).double().numpy()
        clean = victim.actor(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    change = (act - clean) / ((arena.spec.act_high - arena.spec.act_low) / 2)
    cos = (change * d).sum(1) / (np.linalg.norm(change, axis=1) * np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(j, cos + np.linalg.norm(change, axis=1), rtol=1e-4, atol=1e-5)


def test_actor_pushes_the_action_toward_the_direction() -> None:
    eps = 0.02
    victim, arena, actor = _actor("ddpg-hopper", "Hopper-v5", eps)
    obs = _states(arena, 32)
    x = obs[:, :11]
    d = np.random.default_rng(2).uniform(-1, 1, (32, 3))
    with torch.no_grad():
        clean = victim.actor(torch.as_tensor(x, dtype=torch.float32)).double().numpy()

    def cos_with(direction: np.ndarray, target: np.ndarray) -> np.ndarray:
        actor.reset(range(32))
        a = actor.act_toward(obs, direction)
        assert a.shape == (32, 11) and np.all(np.abs(a) <= 1.0)
        with torch.no_grad():
            act = victim.actor(torch.as_tensor(x + eps * a, dtype=torch.float32)).double().numpy()
        change = act - clean
        return (change * target).sum(1) / (np.linalg.norm(change, axis=1) * np.linalg.norm(target, axis=1) + 1e-12)

    # The victim's actions often sit at their bounds (DDPG's tanh saturates), where no perturbation moves
    # them further: the cosine cannot reach 1 on every row. Measured: 0.40 toward d, -0.15 toward -d.
    toward, away = cos_with(d, d), cos_with(-d, d)
    assert toward.mean() > 0.25 and away.mean() < 0.0
    assert (toward > away).mean() > 0.6


def test_actor_respects_the_schedule_and_the_ball() -> None:
    _, arena, actor = _actor(VICTIM, TASK, 0.3, steps=3)
    obs = _states(arena, 16)
    obs[::2, -1] = 0.0  # every other row may not be attacked
    actor.reset(range(16))
    a = actor.act_toward(obs, np.ones((16, 1)))
    assert np.all(a[::2] == 0.0) and np.any(a[1::2] != 0.0) and np.all(np.abs(a) <= 1.0)
    with pytest.raises(ConfigError, match="without a director"):
        actor.act(obs)


def test_director_view_spaces_and_errors() -> None:
    from osrl_arena.attacks.paad import DirectorView
    from osrl_arena.env.role import RoleEnv, role_env

    victim = load_victim(VICTIM)
    env = DirectorView(RoleEnv(TASK, "attacker", {"victim": victim}, eps=0.3, max_episode_steps=20), victim, steps=2)
    assert env.action_space.shape == (1,) and env.observation_space.shape == (4 + 3,)
    with pytest.raises(ArenaError, match="before reset"):
        env.step(np.zeros(1))
    obs, _ = env.reset(seed=0)
    with pytest.raises(ArenaError, match="attacker"):
        env.step(np.zeros(4))  # a perturbation, not a direction
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(np.ones(1))
        assert info["attacked"] in (True, False) and reward <= 0
        steps, done = steps + 1, terminated or truncated
    assert 1 <= steps <= 20  # ends at the time limit, or sooner: this victim falls in 3 steps under d = +1
    with pytest.raises(ArenaError, match="RoleEnv with role 'attacker'"):
        DirectorView(role_env(TASK, "shield", {"victim": victim}, eps=0.3), victim)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("paad")
    run, pol = tmp / "run", tmp / "pol"
    assert main(["train-attacker", "--run", str(run), "--timesteps", "128", *TINY, "--ship", "paad-tiny",
                 "--ship-episodes", "2", "--policies", str(pol)]) == 0
    return run, pol / "paad-tiny.json"


def test_shipped_director_card_and_replay(shipped: tuple[Path, Path]) -> None:
    from osrl_arena.agents import Passthrough
    from osrl_arena.attacks.paad import PAAD
    from osrl_arena.env.play import play_episode

    run, card_path = shipped
    card = json.loads(card_path.read_text())
    assert card["method"] == "paad" and card["paad_steps"] == 2
    assert card["obs_shape"] == [4 + 3] and card["action_shape"] == [1]
    assert "--method paad" in card["command"] and "--paad-steps 2" in card["command"]
    victim = load_victim(VICTIM)
    attacker = make_attacker(f"learned:{card_path.with_suffix('.zip')}", victim)
    assert isinstance(attacker, PAAD) and attacker.steps == 2
    rec = play_episode(attacker, Passthrough(), victim, seed=0, env=ArenaEnv(task=TASK, eps=0.3, max_episode_steps=50))
    assert rec.return_ == card["evaluation"]["learned"]["returns"][0]  # the card replays exactly
    with pytest.raises(ConfigError, match="white-box on the victim"):
        make_attacker(f"learned:{card_path.with_suffix('.zip')}")


def test_director_plays_the_same_alone_and_batched(shipped: tuple[Path, Path]) -> None:
    from osrl_arena.agents import Passthrough
    from osrl_arena.env.batch import play_batch
    from osrl_arena.env.play import play_episode

    _, card_path = shipped
    victim = load_victim(VICTIM)
    make = lambda: make_attacker(f"learned:{card_path.with_suffix('.zip')}", victim)  # noqa: E731
    kw = dict(task=TASK, eps=0.3, max_episode_steps=50)
    seeds = [0, 5, 16, 21]
    batched = play_batch(make(), Passthrough(), victim, seeds, **kw)
    for s, b in zip(seeds, batched):
        a = play_episode(make(), Passthrough(), victim, seed=s, **kw)
        assert (a.return_, a.length, a.attacked_steps) == (b.return_, b.length, b.attacked_steps)


def test_tournament_config_accepts_a_director_and_checks_its_shape(shipped: tuple[Path, Path]) -> None:
    from osrl_arena.tournament.config import _check_learned

    _, card_path = shipped
    _check_learned("attackers[0]", str(card_path.with_suffix(".zip")), TASK)
    with pytest.raises(ConfigError, match="PA-AD attacker for Hopper-v5"):
        _check_learned("attackers[0]", str(card_path.with_suffix(".zip")), "Hopper-v5")


def test_a_run_made_before_a_field_existed_resumes(shipped: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A run's config.json without a field the config gained later holds that field's default."""
    import shutil

    run, _ = shipped
    old = run.parent / "old-run"
    shutil.copytree(run, old)
    cfg = json.loads((old / "config.json").read_text())
    del cfg["history"]  # as a run from before ``history`` existed
    (old / "config.json").write_text(json.dumps(cfg))
    assert main(["train-attacker", "--run", str(old), "--timesteps", "128", *TINY]) == 0
    other = ["rl" if t == "paad" else t for t in TINY]
    assert main(["train-attacker", "--run", str(old), "--timesteps", "128", *other]) == 2
    assert "method: 'paad' -> 'rl'" in capsys.readouterr().err
