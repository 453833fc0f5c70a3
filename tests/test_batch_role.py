"""The batched role view: every episode it plays is the episode its seed gives through the AEC env, bit for
bit, with rows restarting at different steps; SB3 trains on it; agents without reset_rows are refused."""

from __future__ import annotations

import numpy as np
import pytest

from osrl_arena import UniformNoise, play_episode
from osrl_arena.agents import BaseAgent, Mixture
from osrl_arena.env.batch_role import BatchRoleEnv
from osrl_arena.errors import ConfigError
from osrl_arena.rows import BLOCK

VICTIM = "ddpg-invertedpendulum"
KW = dict(eps=1.5, max_episode_steps=60)


def _victim():
    from osrl_arena.victims import load_victim

    try:
        return load_victim(VICTIM)
    except Exception as err:  # pragma: no cover - the victim ships with the repo
        pytest.skip(f"shipped victim missing: {err}")


class TanhAttacker(BaseAgent):
    """A deterministic attacker policy: what the trained role's actions stand for here."""

    role = "attacker"

    def act(self, obs):
        n = self._spec().obs_dim
        return np.tanh(3.0 * obs[:, :n] + 0.5)


class TanhShield(BaseAgent):
    """A deterministic shield policy acting by correction, as the shield view's actions do."""

    role = "shield"

    def correction(self, obs):
        n = self._spec().obs_dim
        return 0.4 * np.tanh(2.0 * obs[:, :n] - obs[:, n:2 * n])

    def act(self, obs):
        return self._spec().corrected_obs(obs, self.correction(obs))


def _play_view(venv, policy, steps):
    """Drive ``venv`` with ``policy`` (actions for the role), collecting each finished row-episode's
    (seed, return, length) and the observations each row saw."""
    policy.setup(venv.spec_)
    obs = venv.reset()
    seeds, returns, lengths = venv.episode_seed.copy(), np.zeros(venv.num_envs), np.zeros(venv.num_envs, int)
    done_episodes = []
    for _ in range(steps):
        act = policy.correction(obs) if isinstance(policy, TanhShield) else policy.act(obs)
        obs, rew, dones, infos = venv.step(act)
        returns += rew.astype(np.float64)
        lengths += 1
        for i in np.flatnonzero(dones):
            done_episodes.append((int(seeds[i]), float(returns[i]), int(lengths[i]), dict(infos[i], row=int(i))))
            returns[i], lengths[i] = 0.0, 0
            seeds[i] = venv.episode_seed[i]
    return done_episodes


def _rewards_as_float32_sum(victim, attacker, shield, seed, **kw):
    """The AEC episode's return summed as the view sums it (float32 rewards, float64 sum)."""
    rec = play_episode(attacker, shield, victim, seed=seed, record_trajectory=True, task="InvertedPendulum-v5", **kw)
    return float(rec.trajectory["reward"].astype(np.float32).astype(np.float64).sum()), rec


def test_shield_view_rows_are_the_aec_episodes_with_a_pool_restarting_rows_mid_batch():
    from osrl_arena.attacks import make_attacker

    victim = _victim()
    pool = "mix(uniform:0.4,fgsm-action:0.6)"
    venv = BatchRoleEnv("InvertedPendulum-v5", "shield", {"victim": victim, "attacker": make_attacker(pool, victim)},
                        rows=4, **KW)
    venv.seed(3)
    episodes = _play_view(venv, TanhShield(), 120)
    assert len({length for _, _, length, _ in episodes}) > 1  # rows end, and restart, at different steps
    assert len(episodes) >= 8
    assert all(seed % BLOCK == info["row"] % BLOCK for seed, _, _, info in episodes)  # each at its seed's position
    for seed, ret, length, info in episodes:
        expected, rec = _rewards_as_float32_sum(victim, make_attacker(pool, victim), TanhShield(), seed, **KW)
        assert (ret, length) == (expected, rec.length), seed
        assert info["TimeLimit.truncated"] == (not rec.terminated)
        assert info["terminal_observation"].shape == venv.observation_space.shape


def test_attacker_view_rows_are_the_aec_episodes_behind_a_drift_shield():
    from osrl_arena.shields.presets import make_shield

    victim = _victim()
    try:
        make_shield("osrl-drift", VICTIM)
    except Exception as err:  # pragma: no cover - the models ship with the repo
        pytest.skip(f"dynamics model missing: {err}")
    venv = BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim, "shield": make_shield("osrl-drift", VICTIM)},
                        rows=BLOCK + 2, **KW)
    venv.seed(11)
    episodes = _play_view(venv, TanhAttacker(), 90)
    assert len({length for _, _, length, _ in episodes}) > 1
    for seed, ret, length, _ in episodes[:12]:
        expected, rec = _rewards_as_float32_sum(victim, TanhAttacker(), make_shield("osrl-drift", VICTIM), seed, **KW)
        assert (ret, length) == (-expected, rec.length), seed  # the attacker's reward is minus the task's


def test_same_seed_same_episodes_and_seeds_follow_the_row():
    victim = _victim()

    def run(seed):
        venv = BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=3, **KW)
        venv.seed(seed)
        return [(s, r, n) for s, r, n, _ in _play_view(venv, TanhAttacker(), 120)]

    a = run(5)
    assert a == run(5) and a != run(6)
    venv = BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=3, **KW)
    venv.seed(5)
    venv.reset()
    assert [int(s) % BLOCK for s in venv.episode_seed] == [0, 1, 2]


def test_sb3_ppo_trains_on_the_batched_view_with_frame_stack_and_normalize():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecFrameStack, VecMonitor, VecNormalize

    victim = _victim()
    venv = VecNormalize(VecFrameStack(VecMonitor(BatchRoleEnv(
        "InvertedPendulum-v5", "attacker", {"victim": victim}, rows=4, **KW)), 2))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256
    assert venv.observation_space.shape == (2 * (4 + 3),)


def test_frame_stack_of_the_batched_view_is_the_one_episode_views_stack():
    """SB3's VecFrameStack on the batched view gives a row the stack stack_history gives its episode."""
    from stable_baselines3.common.vec_env import VecFrameStack

    from osrl_arena.env.role import RoleEnv, stack_history

    victim = _victim()
    venv = VecFrameStack(BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=2, **KW), 3)
    venv.seed(2)
    obs = venv.reset()
    seed = int(venv.venv.episode_seed[1])
    stacked = [obs[1]]
    for _ in range(4):
        obs, *_ = venv.step(np.zeros((2, 4)))
        stacked.append(obs[1])
    single = RoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, **KW)
    # play the same episode through the one-episode view: its episode seed is the row's
    single.np_random = _FixedDraw(seed)
    env = stack_history(single, 3)
    o, _ = env.reset()
    alone = [o]
    for _ in range(4):
        o, *_ = env.step(np.zeros(4))
        alone.append(o)
    assert all(np.array_equal(a, b) for a, b in zip(alone, stacked))


class _FixedDraw:
    """Stands in for RoleEnv's np_random so that its next episode seed is ``seed``."""

    def __init__(self, seed):
        self.seed = seed

    def integers(self, *_):
        return self.seed


class _Remembers(BaseAgent):
    role = "attacker"

    def reset(self, seeds):
        super().reset(seeds)
        self.memory = np.zeros(len(self.rngs))

    def act(self, obs):
        return np.zeros((obs.shape[0], self._spec().obs_dim))


def test_an_agent_with_state_but_no_reset_rows_is_refused_in_one_line():
    victim = _victim()
    agent = _Remembers()
    agent.reset([1, 2])
    with pytest.raises(ConfigError, match="reset_rows"):
        agent.reset_rows([0], [5])
    pool = Mixture([UniformNoise(), _Remembers()], [0.5, 0.5])  # a pool is refused for its member
    pool.reset([1, 2])
    with pytest.raises(ConfigError, match="_Remembers"):
        pool.reset_rows([0], [1])
    venv = BatchRoleEnv("InvertedPendulum-v5", "shield", {"victim": victim, "attacker": _Remembers()}, rows=2, **KW)
    with pytest.raises(ConfigError, match="reset_rows"):
        _play_view(venv, TanhShield(), 80)  # the first restart


def test_reset_rows_leaves_a_row_as_reset_does_and_the_others_alone():
    from osrl_arena.attacks import make_attacker

    victim = _victim()
    pool = make_attacker("mix(uniform:0.5,none:0.5)", victim)
    pool.reset([10, 11, 12])
    before = pool.chosen.copy()
    fresh = make_attacker("mix(uniform:0.5,none:0.5)", victim)
    fresh.reset([10, 99, 12])
    pool.reset_rows([1], [99])
    assert np.array_equal(pool.chosen, fresh.chosen) and pool.chosen[0] == before[0]
    used, fresh_noise = UniformNoise(), UniformNoise()
    used.reset([1, 2])
    first = [r.random() for r in used.rngs]
    used.reset_rows([1], [2])
    fresh_noise.reset([1, 2])
    assert used.rngs[1].random() == fresh_noise.rngs[1].random()  # row 1 starts its stream again
    assert used.rngs[0].random() != first[0]  # row 0's stream goes on


def test_bad_rows_and_actions_are_named():
    victim = _victim()
    with pytest.raises(ValueError, match="rows"):
        BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=0, **KW)
    with pytest.raises(ConfigError, match="at most"):
        BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=10_000, **KW)
    venv = BatchRoleEnv("InvertedPendulum-v5", "attacker", {"victim": victim}, rows=2, **KW)
    venv.reset()
    with pytest.raises(Exception, match="one action per row"):
        venv.step(np.zeros((3, 4)))


TINY_BATCHED = ["--victim", VICTIM, "--attacker", "mix(uniform:0.5,fgsm-critic:0.5)", "--eps", "0.3", "--n-envs", "1",
                "--rows", "4", "--n-steps", "16", "--batch-size", "32", "--n-epochs", "1", "--net-arch", "16",
                "--max-episode-steps", "30", "--eval-every", "64", "--checkpoint-every", "64", "--eval-episodes", "1",
                "--history", "2", "--normalize"]


def test_a_batched_shield_run_trains_resumes_and_ships(tmp_path, capsys):
    import json

    from osrl_arena.cli import main
    from osrl_arena.shields import make_shield

    _victim()
    run, pol = tmp_path / "run", tmp_path / "pol"
    assert main(["train-shield", "--run", str(run), "--timesteps", "64", *TINY_BATCHED]) == 0
    assert main(["train-shield", "--run", str(run), "--timesteps", "128", *TINY_BATCHED, "--ship", "shield-rows",
                 "--ship-episodes", "2", "--policies", str(pol)]) == 0
    out = capsys.readouterr().out
    assert "resuming" in out and "at 64 steps" in out
    card = json.loads((pol / "shield-rows.json").read_text())
    assert card["hyperparameters"]["rows"] == 4 and "--rows 4" in card["command"]
    assert json.loads((run / "final.json").read_text())["timesteps"] == 128
    make_shield(f"learned:{pol / 'shield-rows.zip'}", VICTIM)


@pytest.mark.parametrize("argv, message", [
    (["--rows", "4"], "n_envs must be 1"),
    (["--rows", "4", "--n-envs", "1", "--method", "paad"], "trains with rows 1"),
])
def test_bad_batched_runs_are_one_line_exit_2(argv, message, tmp_path, capsys):
    from osrl_arena.cli import main

    assert main(["train-attacker", "--run", str(tmp_path / "run"), "--victim", VICTIM, "--timesteps", "64", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "run").exists()


def test_batched_evaluation_is_each_rows_first_episode_as_alone():
    from osrl_arena.attacks.training import evaluate_in_batch_role_env

    victim = _victim()
    policy = TanhShield()

    class Model:  # SB3's predict interface over the deterministic policy
        def predict(self, obs, deterministic=True):
            return policy.correction(obs), None

    def venv():
        v = BatchRoleEnv("InvertedPendulum-v5", "shield", {"victim": victim, "attacker": UniformNoise()}, rows=3, **KW)
        policy.setup(v.spec_)
        return v

    v = venv()
    returns = evaluate_in_batch_role_env(Model(), v, seed=7, role="shield")
    v.seed(7)
    v.reset()
    seeds = v.episode_seed.copy()
    assert np.array_equal(returns, evaluate_in_batch_role_env(Model(), venv(), seed=7, role="shield"))
    for ret, seed in zip(returns, seeds):
        assert ret == _rewards_as_float32_sum(victim, UniformNoise(), TanhShield(), int(seed), **KW)[0]
