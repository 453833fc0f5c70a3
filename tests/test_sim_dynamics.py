"""The exact model (dynamics kind ``sim``): MuJoCo stepped from the state the observation gives."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osrl_arena.agents import RandomVictim
from osrl_arena.dynamics import collect, fit, load_dynamics, save_dynamics, split_episodes
from osrl_arena.dynamics.sim import SimDynamics
from osrl_arena.errors import ArtifactError, ConfigError

#: Every task the sim model supports (the arena's MuJoCo tasks and SA_DDPG's layouts).
TASKS = ["InvertedPendulum-v5", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "sa_ddpg/Ant-v5",
         "Reacher-v5", "sa_ddpg/Reacher-v5"]


def random_transitions(task: str, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_t, a_t, x_{t+1}) of uniformly random actions in the task's own env, resetting on termination."""
    import gymnasium as gym

    env = gym.make(task).unwrapped
    rng = np.random.default_rng(seed)
    obs, act, nxt = [], [], []
    x, _ = env.reset(seed=seed)
    for t in range(steps):
        a = rng.uniform(env.action_space.low, env.action_space.high)
        y, _, terminated, _, _ = env.step(a)
        obs.append(x), act.append(a), nxt.append(y)
        x = env.reset(seed=seed + t + 1)[0] if terminated else y
    env.close()
    return np.array(obs), np.array(act), np.array(nxt)


@pytest.mark.parametrize("task", TASKS)
def test_one_step_error_is_rounding_wherever_the_observation_determines_the_state(task):
    obs, act, nxt = random_transitions(task, 300)
    sim = SimDynamics(task)
    err = np.abs(sim.step_numpy(obs, act) - nxt).max(axis=1)
    inexact = sim.inexact(obs)
    assert (~inexact).sum() >= 50  # (random actions clip most of Walker2d's steps)
    assert err[~inexact].max() <= 1e-9, (task, err[~inexact].max())
    # The torch interface gives the same bits (float64 in, float64 out).
    pred = sim.predict(torch.as_tensor(obs[:5]), torch.as_tensor(act[:5]))
    assert pred.dtype == torch.float64
    np.testing.assert_array_equal(pred.numpy(), sim.step_numpy(obs[:5], act[:5]))


@pytest.mark.parametrize("task", ["Walker2d-v5", "Reacher-v5"])
def test_inexact_rows_are_flagged_not_hidden(task):
    # Random actions drive Walker2d's velocities past the observation's +-10 clip and Reacher's second joint
    # past +-pi: there the state is not in the observation, and the flag says so (errors of order 1 and more).
    obs, act, nxt = random_transitions(task, 300)
    sim = SimDynamics(task)
    err = np.abs(sim.step_numpy(obs, act) - nxt).max(axis=1)
    flagged = sim.inexact(obs)
    assert flagged.any() and err[flagged].max() > 1e-3
    if task == "Walker2d-v5":
        assert sim.clipped(obs).any() and sim.clip_bound == 10.0
        assert sim.clip_features.sum() == sim.nv  # every velocity feature is clipped


def test_rows_are_independent_of_their_batch():
    obs, act, _ = random_transitions("Hopper-v5", 40, seed=3)
    sim = SimDynamics("Hopper-v5")
    batch = sim.step_numpy(obs, act)
    alone = np.concatenate([sim.step_numpy(obs[i : i + 1], act[i : i + 1]) for i in range(len(obs))])
    np.testing.assert_array_equal(batch, alone)
    reversed_ = sim.step_numpy(obs[::-1], act[::-1])[::-1]
    np.testing.assert_array_equal(batch, reversed_)


def test_not_differentiable_and_unsupported_tasks_are_one_line_errors():
    sim = SimDynamics("InvertedPendulum-v5")
    x = torch.zeros(2, 4, dtype=torch.float64, requires_grad=True)
    with pytest.raises(ConfigError, match="not differentiable") as err:
        sim.predict(x, torch.zeros(2, 1, dtype=torch.float64))
    assert "\n" not in str(err.value)
    assert not sim.differentiable and sim.rows_independent and sim.dtype == torch.float64
    with pytest.raises(ConfigError, match="supports .*Hopper-v5"):
        SimDynamics("Pendulum-v1")


def test_card_round_trip_and_other_physics_refused(tmp_path):
    data = collect("InvertedPendulum-v5", RandomVictim(), 6, seed=0, max_episode_steps=30)
    train, val, _ = split_episodes(data, seed=0)
    sim, log = fit("sim", train, val, task="InvertedPendulum-v5")
    assert "nothing fitted" in log["method"]
    np.testing.assert_allclose(sim.init_obs_mean.numpy(), train.initial_obs.mean(axis=0), atol=1e-6)
    pt, js = save_dynamics(sim, tmp_path / "dyn-v-sim", card={"task": "InvertedPendulum-v5"})
    loaded, card = load_dynamics(pt)
    assert isinstance(loaded, SimDynamics) and card["model"]["task"] == "InvertedPendulum-v5"
    torch.testing.assert_close(loaded.init_obs_mean, sim.init_obs_mean, rtol=0, atol=0)
    import json

    card["model"]["physics_sha256"] = "0" * 64  # a card made with another MuJoCo model file
    js.write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match="physics sha256"):
        load_dynamics(pt)
    with pytest.raises(ValueError, match="pass task="):
        fit("sim", train, val)


def test_an_osrl_shield_with_the_sim_model_catches_every_perturbation_and_restores_the_truth():
    # OSRL with the exact model: clean steps never fire (the residual is rounding), and a perturbation of
    # eps in every feature (L-inf eps > beta = eps/2) always fires and is replaced by the true observation.
    from osrl_arena.agents import BaseAgent
    from osrl_arena.env.play import play_episode
    from osrl_arena.shields.osrl import OSRLShield

    task = "Hopper-v5"
    data = collect(task, RandomVictim(), 4, seed=0, max_episode_steps=20)
    sim, _ = fit("sim", *split_episodes(data, seed=0)[:2], task=task)

    class Push(BaseAgent):
        role, name = "attacker", "push"

        def act(self, obs):  # +eps on every feature, from step 1 on (step 0 has no prediction to restore)
            spec = self._spec()
            later = np.asarray(obs)[:, spec.obs_dim] > 0
            return np.ones_like(spec.true_obs(obs)) * (spec.attack_allowed(obs) & later)[:, None]

    victim = RandomVictim()
    shield = OSRLShield(sim, "eps/2", beta_first="init-spread", task=task)
    clean = play_episode(Push(), shield, victim, seed=1, task=task, eps=0.05, attack_rate=0.0,
                         max_episode_steps=60, record_trajectory=True)
    assert clean.length > 5 and clean.detections == 0
    attacked = play_episode(Push(), shield, victim, seed=1, task=task, eps=0.05, attack_rate=1.0,
                            max_episode_steps=60, record_trajectory=True)
    tr = attacked.trajectory
    later = np.arange(attacked.length) > 0
    assert tr["detected"][later].all() and not tr["detected"][0]
    exact = later & ~sim.inexact(tr["true_obs"])
    assert exact.sum() > 5
    np.testing.assert_allclose(tr["shielded_obs"][exact], tr["true_obs"][exact], rtol=0, atol=1e-9)


def test_unsure_pass_leaves_the_rows_the_model_flags_untested():
    # Walker2d under random actions clips its velocities: with unsure="pass" those rows (the prediction's input
    # flagged by the model) pass x~ untested; every other row is tested as before.
    from osrl_arena.env import ArenaEnv
    from osrl_arena.shields.osrl import OSRLShield

    task = "Walker2d-v5"
    obs, act, nxt = random_transitions(task, 120, seed=1)
    sim = SimDynamics(task)
    arena = ArenaEnv(task=task, eps=0.01)
    spec = arena.spec
    arena.close()
    n = len(obs)
    x_tilde = nxt + 0.02  # every feature off by 2 eps: any tested row fires
    shield_obs = np.column_stack([x_tilde, obs, act, np.zeros(n)])
    fired = {}
    for unsure in ("check", "pass"):
        shield = OSRLShield(sim, "eps/2", unsure=unsure, task=task)
        shield.setup(spec)
        shield.reset(list(range(n)))
        shield.act(shield_obs)
        fired[unsure] = shield.detected.copy()
    flagged = sim.inexact(obs)
    assert flagged.any() and (~flagged).any()
    assert fired["check"].all()
    np.testing.assert_array_equal(fired["pass"], ~flagged)
    with pytest.raises(ConfigError, match="needs a model that flags"):
        from osrl_arena.dynamics import LinearDynamics

        OSRLShield(LinearDynamics(2, 1), unsure="pass")
