"""Tests of osrl_arena.attacks on a tiny fake victim (random tanh MLPs) and a fake OSRL shield."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.attacks import ATTACKER_NAMES, make_attacker
from osrl_arena.attacks.common import finalize
from osrl_arena.attacks.fgsm import FGSM
from osrl_arena.attacks.pgd import PGD
from osrl_arena.attacks.shield_aware import ShieldAware
from osrl_arena.attacks.timed import TimedAttack, collect_clean_states
from osrl_arena.errors import ArenaError, ArtifactError, ConfigError

N, M = 5, 2
ACT_HIGH = 2.0


# ---------------------------------------------------------------------------------------- fakes


class _Scale(nn.Module):
    def __init__(self, s: float) -> None:
        super().__init__()
        self.s = s

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.s * x


class _Critic(nn.Module):
    def __init__(self, n: int, m: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n + m, 16), nn.Tanh(), nn.Linear(16, 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1))


class FakeVictim(BaseAgent):
    """The victim interface: differentiable ``actor``, ``critic`` (or None), numpy ``act``."""

    role = "victim"

    def __init__(
        self, seed: int = 0, n: int = N, m: int = M, critic: bool = True, constant: bool = False, high: float = ACT_HIGH
    ) -> None:
        super().__init__()
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.actor = nn.Sequential(nn.Linear(n, 16), nn.Tanh(), nn.Linear(16, m), nn.Tanh(), _Scale(high))
            self.critic = _Critic(n, m) if critic else None
        if constant:  # zero gradient everywhere
            with torch.no_grad():
                self.actor[0].weight.zero_()

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.actor(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()


VICTIM = FakeVictim(0)


class FakeDynamics:
    def __init__(self, n: int = N, m: int = M) -> None:
        g = np.random.default_rng(7)
        self.a = torch.as_tensor(np.eye(n) + 0.05 * g.normal(size=(n, n)), dtype=torch.float32)
        self.b = torch.as_tensor(0.1 * g.normal(size=(m, n)), dtype=torch.float32)

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return obs @ self.a + act @ self.b


class FakeShield:
    """Only what the attacker may read of a shield: a dynamics model, beta and the norm."""

    def __init__(self, beta=0.2, norm: str = "linf") -> None:
        self.dynamics = FakeDynamics()
        self.beta = beta
        self.norm = norm


def make_spec(eps=0.1, low=-np.inf, high=np.inf, n: int = N, rate: float = 1.0) -> ArenaSpec:
    return ArenaSpec(
        task="Fake-v0",
        obs_dim=n,
        act_dim=M,
        eps=np.broadcast_to(np.asarray(eps, float), (n,)).copy(),
        low=np.broadcast_to(np.asarray(low, float), (n,)).copy(),
        high=np.broadcast_to(np.asarray(high, float), (n,)).copy(),
        act_low=np.full(M, -ACT_HIGH),
        act_high=np.full(M, ACT_HIGH),
        max_episode_steps=100,
        attack_rate=rate,
        schedule="budget",
    )


def attacker_obs(x: np.ndarray, allowed=True, t: int = 0) -> np.ndarray:
    n = x.shape[0]
    allowed = np.broadcast_to(np.asarray(allowed, float), (n,))
    return np.column_stack([x, np.full(n, t / 100), np.ones(n), allowed])


def make(name: str, spec: ArenaSpec, seeds, victim=VICTIM, **kw):
    if name.startswith("timed"):
        kw.setdefault("threshold", -np.inf)  # always fire: no calibration needed
    if name in ("shield-aware", "drift-aware"):  # drift-aware against a non-drift shield: shield-aware
        kw.setdefault("shield", FakeShield())
    if name in ("rs", "rs-mad"):  # the toy victim has no robust-Sarsa critic: its own critic stands in
        kw.setdefault("critic", victim.critic)
        if name == "rs-mad":
            kw.setdefault("ratio", 0.5)
    agent = make_attacker(name, victim, **kw)
    agent.setup(spec)
    agent.reset(list(seeds))
    return agent


def run(agent, spec: ArenaSpec, x: np.ndarray, allowed=True, steps: int = 1) -> np.ndarray:
    """Act ``steps`` times on ``x`` (observing in between, as the arena does); the last action."""
    for t in range(steps):
        a = agent.act(attacker_obs(x, allowed, t))
        xt = x + spec.eps * a
        agent.observe({"shielded_obs": xt, "victim_action": VICTIM.act(xt)})
    return a


NAMES = [n for n in ATTACKER_NAMES if not n.startswith(("learned", "mix("))]  # the two patterns: a file, a pool
GRADIENT = ["fgsm-critic", "fgsm-action", "pgd-critic", "pgd-action", "timed-value", "timed-action", "shield-aware"]


def objective(x: np.ndarray, a: np.ndarray, spec: ArenaSpec, kind: str) -> np.ndarray:
    """The attack objective, computed here independently of the package."""
    xs = torch.as_tensor(x, dtype=torch.float32)
    xt = torch.as_tensor(x + spec.eps * a, dtype=torch.float32)
    with torch.no_grad():
        if kind == "critic":
            return -VICTIM.critic(xs, VICTIM.actor(xt)).reshape(-1).double().numpy()
        d = (VICTIM.actor(xt) - VICTIM.actor(xs)) / ACT_HIGH
        return (d**2).sum(-1).double().numpy()


# ---------------------------------------------------------------------------- property: the ball


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(NAMES),
    n=st.integers(1, 64),
    scale=st.sampled_from([1.0, 10.0, 1e4, 1e12, 1e30, 1e300]),
    eps_choice=st.sampled_from(["const", "mixed", "with-zero", "huge"]),
    bounded=st.sampled_from(["none", "finite", "tight", "huge"]),
    seed=st.integers(0, 2**31 - 1),
    steps=st.integers(1, 2),
)
def test_never_leaves_ball_or_bounds(name, n, scale, eps_choice, bounded, seed, steps):
    g = np.random.default_rng(seed)
    eps = {
        "const": np.full(N, 0.1),
        "mixed": g.choice([1e-3, 0.1, 1.0, 3.0], size=N),
        "with-zero": np.array([0.0, 0.1, 0.3, 0.0, 1.0]),
        "huge": np.full(N, 1e6),
    }[eps_choice]
    low, high = {
        "none": (-np.inf, np.inf),
        "finite": (-scale, scale),
        "tight": (-0.05 * scale, 0.05 * scale),
        "huge": (-1e308, 1e308),
    }[bounded]
    spec = make_spec(eps, low, high)
    x = g.normal(size=(n, N)) * scale
    # Put some features exactly on a bound, and some just outside it (allowed: the true state may be).
    if np.isfinite(low):
        x[g.random((n, N)) < 0.15] = low
        x[g.random((n, N)) < 0.15] = high
        x[g.random((n, N)) < 0.05] = high + g.random() * 2 * eps.max()
    agent = make(name, spec, range(n))
    a = run(agent, spec, x, allowed=g.random(n) < 0.8, steps=steps)
    assert a.shape == (n, N) and np.isfinite(a).all() and (np.abs(a) <= 1).all()
    xt = x + spec.eps * a  # what the arena perceives, before its own clip
    assert (np.abs(xt - x) <= spec.eps).all()  # tolerance 0
    inb = (x >= spec.low) & (x <= spec.high)
    assert ((xt >= spec.low) & (xt <= spec.high))[inb].all()
    arena = np.clip(x + spec.eps * np.clip(a, -1, 1), spec.low, spec.high)
    assert (np.abs(arena - x) <= spec.eps)[inb.all(axis=1)].all()


def test_repair_is_exact_where_naive_rounding_leaves_the_ball():
    spec = make_spec(0.1)
    x = np.ones((1, N))
    assert (x + 0.1 * np.ones((1, N)) - x > 0.1).all()  # the float trap
    a = finalize(np.ones((1, N)), x, spec)
    assert (x + 0.1 * a - x <= 0.1).all() and (a > 1 - 1e-12).all()


@pytest.mark.parametrize("name", NAMES)
def test_zero_where_not_allowed(name):
    spec = make_spec(0.2)
    g = np.random.default_rng(1)
    x = g.normal(size=(12, N))
    allowed = np.arange(12) % 3 != 0
    a = run(make(name, spec, range(12)), spec, x, allowed=allowed, steps=2)
    assert (a[~allowed] == 0).all()
    if name not in ("none", "shield-aware", "drift-aware"):  # shield-aware: rows far from the prediction are left alone
        assert (np.abs(a[allowed]).sum(axis=1) > 0).all()


# -------------------------------------------------------------------------------------- FGSM/PGD


def _vmapped_grad(fn, x: np.ndarray, a: np.ndarray) -> np.ndarray:
    xs = torch.as_tensor(x, dtype=torch.float32)
    at = torch.as_tensor(a, dtype=torch.float32)
    return torch.func.vmap(torch.func.grad(fn, argnums=1))(xs, at).detach().double().numpy()


def test_fgsm_critic_is_eps_sign_of_independent_gradient():
    eps = np.array([0.05, 0.1, 0.2, 0.5, 1.0])
    spec = make_spec(eps)
    x = np.random.default_rng(2).normal(size=(32, N))

    def q_of_delta(xi, d):  # Q(x, pi(x + delta)), one row
        return VICTIM.critic(xi[None], VICTIM.actor((xi + d)[None]))[0, 0]

    g = _vmapped_grad(q_of_delta, x, np.zeros_like(x))
    a = make("fgsm-critic", spec, range(32)).act(attacker_obs(x))
    clear = np.abs(g) > 1e-6 * np.abs(g).max()
    assert clear.mean() > 0.95
    # Equal up to the float repair (x + eps * a must stay within eps of x in float64: a may lose an ulp).
    np.testing.assert_array_equal(np.sign(a)[clear], -np.sign(g)[clear])
    np.testing.assert_allclose((eps * a)[clear], (-eps * np.sign(g))[clear], rtol=1e-14, atol=0)


def test_fgsm_action_steps_from_the_seeded_random_start():
    spec = make_spec(0.3)
    x = np.random.default_rng(3).normal(size=(16, N))
    seeds = list(range(100, 116))
    a0 = np.stack([np.random.default_rng(s).uniform(-1, 1, N) for s in seeds])  # documented: one draw per row

    def j(xi, ai):
        d = (VICTIM.actor((xi + 0.3 * ai)[None]) - VICTIM.actor(xi[None])) / ACT_HIGH
        return (d**2).sum()

    g = _vmapped_grad(j, x, a0)
    a = make("fgsm-action", spec, seeds).act(attacker_obs(x))
    clear = np.abs(g) > 1e-6 * np.abs(g).max()
    np.testing.assert_allclose(a[clear], np.clip(a0 + np.sign(g), -1, 1)[clear], atol=1e-12)


@pytest.mark.parametrize("kind", ["critic", "action"])
def test_pgd_objective_at_least_fgsm(kind):
    spec = make_spec(0.5, low=-2.0, high=2.0)
    x = np.clip(np.random.default_rng(4).normal(size=(64, N)), -2, 2)
    seeds = range(64)
    a_f = make(f"fgsm-{kind}", spec, seeds).act(attacker_obs(x))
    a_p = make(f"pgd-{kind}", spec, seeds).act(attacker_obs(x))
    j_f, j_p = objective(x, a_f, spec, kind), objective(x, a_p, spec, kind)
    assert (j_p >= j_f - 1e-6 * (1 + np.abs(j_f))).all()
    assert j_p.mean() > j_f.mean()  # and PGD does find better points


def test_critic_objective_needs_a_critic():
    with pytest.raises(ConfigError, match="critic"):
        FGSM(FakeVictim(critic=False), objective="critic")
    with pytest.raises(ConfigError, match="objective"):
        PGD(VICTIM, objective="value")
    FGSM(FakeVictim(critic=False), objective="action")  # fine


def test_setup_rejects_a_victim_of_another_task():
    with pytest.raises(ConfigError, match="trained on this task"):
        FGSM(VICTIM, "action").setup(make_spec(0.1, n=7))


def test_act_rejects_bad_observations_and_batch_sizes():
    spec = make_spec(0.1)
    agent = make("pgd-action", spec, range(3))
    with pytest.raises(ArenaError, match="shape"):
        agent.act(np.zeros((3, N)))  # attacker obs lack [t/T, budget, allowed]
    with pytest.raises(RuntimeError, match="reset"):
        agent.act(attacker_obs(np.zeros((4, N))))


# ---------------------------------------------------------------------------------- randomness


@pytest.mark.parametrize("name", ["uniform", "gaussian", "fgsm-action", "pgd-action", "pgd-critic", "shield-aware"])
def test_same_seeds_same_perturbations(name):
    spec = make_spec(0.2)
    x = np.random.default_rng(5).normal(size=(8, N))
    runs = [run(make(name, spec, seeds), spec, x, steps=3) for seeds in (range(8), range(8), range(1, 9))]
    np.testing.assert_array_equal(runs[0], runs[1])
    if name != "pgd-critic":  # PGD-critic ends in the same corner of the ball from any start on this victim
        assert not np.array_equal(runs[0], runs[2])


@pytest.mark.parametrize("name", ["uniform", "fgsm-action", "pgd-action"])
def test_random_starts_do_not_depend_on_the_batch(name):
    spec = make_spec(0.2)
    flat = FakeVictim(constant=True)  # zero gradient: FGSM/PGD-action return their random start
    x = np.random.default_rng(6).normal(size=(5, N))
    seeds = [11, 22, 33, 44, 55]
    full = run(make(name, spec, seeds, victim=flat), spec, x, steps=2)
    for rows in ([2], [4, 0], [3, 1, 2]):
        part = run(make(name, spec, [seeds[r] for r in rows], victim=flat), spec, x[rows], steps=2)
        np.testing.assert_array_equal(part, full[rows])


@pytest.mark.parametrize("name", GRADIENT)
def test_rows_do_not_depend_on_the_batch(name):
    # Exact on any BLAS: every torch forward runs on 16-row blocks with each row at its own position
    # (osrl_arena.rows), so a row's action depends on its own observation, seed and position only. The
    # drivers keep an episode at the position its seed gives; here the other rows change, or are not allowed.
    spec = make_spec(0.2)
    rng = np.random.default_rng(6)
    x = rng.normal(size=(40, N))
    seeds = list(range(100, 140))
    full = run(make(name, spec, seeds), spec, x, steps=3)
    for keep in ([2], [4, 0], list(range(5, 30))):
        other = np.setdiff1d(np.arange(40), keep)
        y = x.copy()
        y[other] = rng.normal(size=(len(other), N))
        allowed = np.isin(np.arange(40), keep) | (rng.random(40) < 0.5)
        part = run(make(name, spec, [s if i in keep else 7000 + i for i, s in enumerate(seeds)]), spec, y, allowed, steps=3)
        np.testing.assert_array_equal(part[keep], full[keep])


# -------------------------------------------------------------------------------------- timed


@pytest.mark.parametrize("criterion,tol", [("value_drop", 0.01), ("action", 0.08)])
def test_timed_attack_hits_its_target_rate_on_clean_states(criterion, tol):
    spec = make_spec(0.2, rate=0.25)
    states = np.random.default_rng(8).normal(size=(400, N))
    agent = TimedAttack(VICTIM, criterion=criterion)
    agent.setup(spec)
    with pytest.raises(RuntimeError, match="calibrate"):
        agent.reset(range(400))
        agent.act(attacker_obs(states))
    thr = agent.calibrate(states)  # target = spec.attack_rate
    agent.reset(range(400))
    a = agent.act(attacker_obs(states))
    fired = np.abs(a).sum(axis=1) > 0
    assert abs(fired.mean() - 0.25) <= tol
    assert agent.realised_rate == fired.mean() and agent.stats()["threshold"] == thr


def test_timed_value_criterion_is_the_q_drop_of_fgsm():
    spec = make_spec(0.2)
    x = np.random.default_rng(9).normal(size=(10, N))
    agent = TimedAttack(VICTIM, "value_drop")
    agent.setup(spec)
    c = agent.criterion_values(x, np.zeros_like(x))
    fgsm = make("fgsm-critic", spec, range(10)).act(attacker_obs(x))
    drop = objective(x, fgsm, spec, "critic") - objective(x, np.zeros_like(x), spec, "critic")
    np.testing.assert_allclose(c, drop, rtol=1e-5, atol=1e-6)


def test_collect_clean_states_plays_clean_arena_episodes():
    victim = FakeVictim(n=4, m=1)
    s = collect_clean_states(victim, "InvertedPendulum-v5", 60, seed=3)
    assert s.shape == (60, 4) and np.isfinite(s).all()
    np.testing.assert_array_equal(s, collect_clean_states(victim, "InvertedPendulum-v5", 60, seed=3))


# --------------------------------------------------------------------------------- shield-aware


def _shield_episode(shield: FakeShield, spec: ArenaSpec, n: int, steps: int, noise: float, seed: int = 0):
    """Run the attacker against a passing shield; yield (x, x~, x^) for steps after the first."""
    g = np.random.default_rng(seed)
    agent = make("shield-aware", spec, range(n), shield=shield)
    x = g.normal(size=(n, N))
    for t in range(steps):
        a = agent.act(attacker_obs(x, t=t))
        xt = x + spec.eps * a
        u = VICTIM.act(xt)
        agent.observe({"shielded_obs": xt, "victim_action": u})
        if t:
            yield x, xt, xhat, a
        with torch.no_grad():
            xhat = shield.dynamics.predict(torch.as_tensor(xt, dtype=torch.float32), torch.as_tensor(u, dtype=torch.float32)).double().numpy()
        x = xhat + noise * g.normal(size=(n, N))


@pytest.mark.parametrize("norm,beta", [
    ("linf", 0.2), ("linf", np.array([0.1, 0.2, 0.3, 0.2, 0.15])), ("l2", 0.25), ("l2", np.array([0.1, 0.2, 0.3, 0.2, 0.15])),
    ("l2sq", 0.0625), ("l2sq", np.array([0.01, 0.04, 0.09, 0.04, 0.0225])),
])
def test_shield_aware_stays_within_beta_of_the_prediction(norm, beta):
    spec = make_spec(0.1)
    attacked = 0
    for x, xt, xhat, a in _shield_episode(FakeShield(beta, norm), spec, n=32, steps=6, noise=0.1):
        hit = np.abs(a).sum(axis=1) > 0
        attacked += hit.sum()
        if norm == "linf":
            assert (np.abs(xt - xhat) <= beta)[hit].all()
        elif norm == "l2":
            assert (np.linalg.norm((xt - xhat) / beta, axis=1) <= 1)[hit].all()
        else:  # the squared distance, sum d^2 / beta, against 1
            assert ((np.square(xt - xhat) / beta).sum(axis=1) <= 1)[hit].all()
        assert (np.abs(xt - x) <= spec.eps).all()
    assert attacked > 0.5 * 32 * 5


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    norm=st.sampled_from(["linf", "l2", "l2sq"]),
    seed=st.integers(0, 2**31 - 1),
    beta_scale=st.sampled_from([1e-4, 1e-2, 0.1, 1.0, 10.0]),
    per_feature=st.booleans(),
    eps=st.sampled_from([1e-3, 0.05, 0.3, 3.0]),
    offset=st.sampled_from([0.0, 0.01, 0.1, 1.0]),
    bounded=st.booleans(),
)
def test_shield_aware_stays_inside_each_norms_undetected_region(norm, seed, beta_scale, per_feature, eps, offset, bounded):
    # Property: whatever the prediction, beta and budget, every row shield-aware perturbs lies in the eps-box,
    # the bounds and the shield's undetected region (a box for linf, box and ellipsoid for l2 and l2sq):
    # the shield's own score (exceed_score) is <= 1 there.
    from osrl_arena.shields.osrl import exceed_score

    g = np.random.default_rng(seed)
    beta = beta_scale * (g.uniform(0.2, 2.0, size=N) if per_feature else 1.0)
    spec = make_spec(eps, low=-1.5 if bounded else -np.inf, high=1.5 if bounded else np.inf)
    shield = FakeShield(beta, norm)
    agent = make("shield-aware", spec, range(16), shield=shield)
    x = g.uniform(-1.0, 1.0, size=(16, N))
    out = np.clip(x + offset * g.normal(size=(16, N)), spec.low, spec.high)  # what the shield last output
    u = VICTIM.act(out)
    agent.act(attacker_obs(x))  # step 0: the first-step rule
    agent.observe({"shielded_obs": out, "victim_action": u})
    a = agent.act(attacker_obs(x, t=1))
    with torch.no_grad():
        xhat = shield.dynamics.predict(torch.as_tensor(out, dtype=torch.float32), torch.as_tensor(u, dtype=torch.float32)).double().numpy()
    xt = np.clip(x + spec.eps * a, spec.low, spec.high)
    hit = np.abs(a).sum(axis=1) > 0
    assert (np.abs(xt - x) <= spec.eps * (1 + 1e-12)).all() and (xt >= spec.low).all() and (xt <= spec.high).all()
    assert (exceed_score(xt - xhat, np.broadcast_to(beta, (N,)), norm) <= 1.0)[hit].all()


def test_shield_aware_does_not_attack_when_the_sets_are_disjoint():
    spec = make_spec(0.1)
    for x, xt, xhat, a in _shield_episode(FakeShield(0.2, "linf"), spec, n=16, steps=3, noise=5.0):
        far = (np.abs(x - xhat) > 0.2 + 0.1 + 1e-9).any(axis=1)
        assert far.any() and (a[far] == 0).all()


def test_shield_aware_first_step_is_plain_pgd_without_a_first_step_rule():
    spec = make_spec(0.2)
    x = np.random.default_rng(10).normal(size=(6, N))
    first = make("shield-aware", spec, range(6)).act(attacker_obs(x))
    np.testing.assert_array_equal(first, make("pgd-action", spec, range(6)).act(attacker_obs(x)))


def test_shield_aware_observe_needs_the_arena_info():
    agent = make("shield-aware", make_spec(0.1), range(2))
    with pytest.raises(ArenaError, match="shielded_obs"):
        agent.observe({"victim_action": np.zeros((2, M))})
    with pytest.raises(ArenaError, match="expected"):
        agent.observe({"shielded_obs": np.zeros((3, N)), "victim_action": np.zeros((3, M))})
    with pytest.raises(ConfigError, match="shield"):
        ShieldAware(VICTIM, shield=object())


# ------------------------------------------------------------------------------------- registry


def test_registry_names_and_errors():
    spec = make_spec(0.1)
    for name in NAMES:
        assert make(name, spec, [0]).act(attacker_obs(np.zeros((1, N)))).shape == (1, N)
    with pytest.raises(ValueError, match="Did you mean 'pgd-action'"):
        make_attacker("pgd-actoin", VICTIM)
    with pytest.raises(ConfigError, match="needs the shield"):
        make_attacker("shield-aware", VICTIM)
    with pytest.raises(ConfigError, match="needs the victim"):
        make_attacker("fgsm-critic")
    with pytest.raises(ConfigError, match="fixes objective"):
        make_attacker("fgsm-critic", VICTIM, objective="action")
    with pytest.raises(ConfigError, match="bad options"):
        make_attacker("pgd-critic", VICTIM, stpes=3)
    with pytest.raises(ArtifactError, match="no such file"):
        make_attacker("learned:policies/no-such-attacker.zip")
    with pytest.raises(ConfigError, match="needs a path"):
        make_attacker("learned:")


# ---------------------------------------------------------------------------------------- learned


def test_learned_attacker_loads_an_sb3_policy_without_unpickling(tmp_path):
    import gymnasium as gym
    from stable_baselines3 import PPO

    class RoleView(gym.Env):  # the attacker role view's spaces, for N = 5
        observation_space = gym.spaces.Box(-np.inf, np.inf, (N + 3,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (N,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(N + 3), {}

        def step(self, action):
            return np.zeros(N + 3), 0.0, True, False, {}

    model = PPO("MlpPolicy", RoleView(), n_steps=16, batch_size=16, seed=0, policy_kwargs={"net_arch": [8]})
    with torch.no_grad():
        model.policy.action_net.bias.fill_(0.3)  # so that clipping and masking show
    model.save(tmp_path / "attacker.zip")
    spec = make_spec(0.1, low=-1.0, high=1.0)
    agent = make_attacker(f"learned:{tmp_path / 'attacker.zip'}", algo="ppo")
    agent.setup(spec)
    agent.reset(range(6))
    x = np.random.default_rng(11).uniform(-1, 1, size=(6, N))
    obs = attacker_obs(x, allowed=[1, 1, 1, 0, 1, 1])
    a = agent.act(obs)
    expected, _ = model.predict(obs, deterministic=True)
    lo, hi = np.clip((spec.low - x) / spec.eps, -1, 1), np.clip((spec.high - x) / spec.eps, -1, 1)
    expected = np.clip(expected, lo, hi)
    expected[3] = 0.0
    np.testing.assert_allclose(a, expected, atol=1e-6)
    with pytest.raises(ArtifactError, match="attacker role view"):
        agent.setup(make_spec(0.1, n=4))


# ---------------------------------------------------------------------------- against the real arena


def _fit_linear_shield(task: str, beta, norm: str, first_step: str = "mean"):
    """An OSRLShield whose linear dynamics are fitted by least squares on random-action transitions."""
    import gymnasium as gym

    from osrl_arena.dynamics.models import LinearDynamics
    from osrl_arena.shields.osrl import OSRLShield

    env = gym.make(task)
    g = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    rows, nxt, init = [], [], [obs]
    for _ in range(3000):
        act = g.uniform(env.action_space.low, env.action_space.high)
        new, _, term, trunc, _ = env.step(act)
        rows.append(np.concatenate([obs, act, [1.0]]))
        nxt.append(new)
        obs = new
        if term or trunc:
            obs, _ = env.reset()
            init.append(obs)
    env.close()
    coef, *_ = np.linalg.lstsq(np.array(rows), np.array(nxt), rcond=None)
    n, m = env.observation_space.shape[0], env.action_space.shape[0]
    model = LinearDynamics(n, m)
    with torch.no_grad():
        model.A.copy_(torch.as_tensor(coef[:n].T, dtype=torch.float32))
        model.B.copy_(torch.as_tensor(coef[n : n + m].T, dtype=torch.float32))
        model.c.copy_(torch.as_tensor(coef[n + m], dtype=torch.float32))
    model.set_statistics(init_obs_mean=torch.as_tensor(np.mean(init, axis=0)))
    return OSRLShield(model, beta=beta, norm=norm, first_step=first_step, task=task)


@pytest.mark.parametrize("norm", ["linf", "l2", "l2sq"])
def test_shield_aware_is_never_detected_by_the_real_osrl_shield(norm):
    from osrl_arena.env.play import play_episode

    task, eps = "InvertedPendulum-v5", 0.3
    shield = _fit_linear_shield(task, "eps/2", norm)
    victim = FakeVictim(n=4, m=1, high=3.0)
    counts = {}
    for name in ("shield-aware", "pgd-action"):
        attacked = detected_when_attacked = 0
        for seed in range(3):
            kw = {"shield": shield} if name == "shield-aware" else {}
            rec = play_episode(
                make_attacker(name, victim, **kw), shield, victim, seed=seed, task=task, eps=eps,
                max_episode_steps=60, record_trajectory=True,
            )
            tr = rec.trajectory
            attacked += int(tr["attacked"].sum())
            detected_when_attacked += int((tr["attacked"] & tr["detected"]).sum())
        counts[name] = (attacked, detected_when_attacked)
    assert counts["shield-aware"][0] > 0 and counts["shield-aware"][1] == 0
    assert counts["pgd-action"][1] > 0  # the shield does catch the unaware attack


@pytest.mark.parametrize("name", ["pgd-critic", "shield-aware", "timed-action"])
def test_lockstep_engine_gives_the_records_of_single_episodes(name):
    from osrl_arena.env.play import play_episode
    from osrl_arena.env.batch import play_batch

    task = "InvertedPendulum-v5"
    shield = _fit_linear_shield(task, "eps/2", "linf")
    victim = FakeVictim(n=4, m=1, high=3.0)
    kw = {"shield": shield} if name == "shield-aware" else {"threshold": 0.05} if name == "timed-action" else {}
    env_kw = dict(task=task, eps=0.3, max_episode_steps=40, schedule="budget", attack_rate=0.5)
    seeds = [3, 1, 4, 1, 5]
    batch = play_batch(make_attacker(name, victim, **kw), shield, victim, seeds, **env_kw)
    alone = [play_episode(make_attacker(name, victim, **kw), shield, victim, seed=s, **env_kw) for s in seeds]
    assert batch == alone
    assert sum(r.attacked_steps for r in batch) > 0
