"""A minimal closed loop (env -> [attacker] -> shield -> victim -> env) for calibrating and checking shields.

Not the arena (:mod:`osrl_arena.env`): no schedules, budgets or records, attack at every step or none. It
exists so that a shield can be calibrated where it is trained without depending on the arena, and it
follows the same conventions: x~ = clip(x + eps * clip(a, -1, 1), low, high); the shield observes
``[x~, its last output, the victim's last action, first step]`` with zeros for the last two at the first
step; the victim acts on the shield's output; its action is clipped into the action space.

Episodes run in lockstep, one batched call per role per step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from osrl_arena.dynamics.data import checked_action, setup_agent, spec_for_env


@dataclass(frozen=True)
class LoopResult:
    """Per-step outcomes of lockstep episodes; arrays are (E, T) with ``valid`` marking real steps.

    Attributes:
        fired: the shield's ``detected`` flag (False for a shield without one).
        attacked: whether an attacker perturbed that step.
        valid: step t of episode e happened.
        returns: (E,) undiscounted returns. lengths: (E,) episode lengths.
    """

    fired: np.ndarray
    attacked: np.ndarray
    valid: np.ndarray
    returns: np.ndarray
    lengths: np.ndarray

    @property
    def firing_rate(self) -> float:
        """Fired steps / steps, over all episodes."""
        return float(self.fired[self.valid].mean()) if self.valid.any() else 0.0

    @property
    def detection_rate(self) -> float:
        """Fired attacked steps / attacked steps (the TPR); NaN when nothing was attacked."""
        m = self.valid & self.attacked
        return float(self.fired[m].mean()) if m.any() else float("nan")


def make_envs(task: str, n: int, max_episode_steps: int | None = None) -> list[gym.Env]:
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    return [gym.make(task, **kwargs) for _ in range(n)]


def run_episodes(
    envs: Sequence[gym.Env],
    task: str,
    shield: Any,
    victim: Any,
    seeds: Sequence[int],
    *,
    attacker: Any = None,
    eps: float | np.ndarray | None = None,
    unit: np.ndarray | None = None,
) -> LoopResult:
    """Play one episode per env in lockstep; env e is reset with ``seeds[e]``, the agents' row e too.

    ``eps`` (default: the task's small paper eps) enters the spec the agents are set up with; it scales the
    attacker's action and the shield's eps-dependent rules (beta = eps/2, projection); with ``unit`` (a victim
    card's ``obs_scale``) eps is in those units.
    """
    n = len(envs)
    if len(seeds) != n:
        raise ValueError(f"one seed per env expected: {n} envs, got {len(seeds)} seeds")
    spec = spec_for_env(envs[0], task, eps, unit)
    agent_seeds = [int(s) for s in np.random.SeedSequence([int(s) for s in seeds]).generate_state(n)]
    for agent in (shield, victim, attacker):
        if agent is not None:
            setup_agent(agent, spec, agent_seeds)
    t_max = spec.max_episode_steps
    fired = np.zeros((n, t_max), dtype=bool)
    attacked = np.zeros((n, t_max), dtype=bool)
    valid = np.zeros((n, t_max), dtype=bool)
    returns, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
    x = np.stack([np.asarray(env.reset(seed=int(s))[0], dtype=np.float64).reshape(-1) for env, s in zip(envs, seeds)])
    last_out, last_act = np.zeros((n, spec.obs_dim)), np.zeros((n, spec.act_dim))
    alive = np.ones(n, dtype=bool)
    for t in range(t_max):
        if not alive.any():
            break
        x_tilde = x
        if attacker is not None:
            info = np.column_stack([x, np.full(n, t / t_max), np.ones(n), np.ones(n)])
            a = np.clip(np.asarray(attacker.act(info), dtype=np.float64), -1.0, 1.0)
            x_tilde = np.clip(x + spec.eps * a, spec.low, spec.high)
            attacked[:, t] = alive
        first = np.full((n, 1), 1.0 if t == 0 else 0.0)
        out = np.asarray(shield.act(np.hstack([x_tilde, last_out, last_act, first])), dtype=np.float64)
        fired[:, t] = np.asarray(getattr(shield, "detected", np.zeros(n, bool)), dtype=bool) & alive
        act = checked_action(victim, victim.act(out.copy()), n, spec)
        valid[:, t] = alive
        for e in np.flatnonzero(alive):
            nxt, r, terminated, truncated, _ = envs[e].step(act[e].astype(envs[e].action_space.dtype))
            x[e] = np.asarray(nxt, dtype=np.float64).reshape(-1)
            returns[e] += float(r)
            lengths[e] += 1
            alive[e] = not (terminated or truncated)
        last_out, last_act = out, act
    return LoopResult(fired, attacked, valid, returns, lengths)


def _seeds(seed: int, episodes: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence([int(seed), 0xCA1]).generate_state(episodes)]


def calibrate_beta(
    shield: Any,
    victim: Any,
    task: str,
    target_fpr: float = 0.01,
    *,
    episodes: int = 20,
    seed: int = 0,
    iterations: int = 10,
    max_episode_steps: int | None = None,
    scale: np.ndarray | None = None,
    scale_first: np.ndarray | None = None,
) -> dict:
    """beta = s * scale, beta_first = s * scale_first, with s the smallest found whose CLOSED-LOOP clean
    firing rate is <= ``target_fpr``.

    Closed loop because a false alarm feeds the shield's prediction back as its next input (it predicts
    from its own output), so alarms cascade: a quantile of the open-loop 1-step residual underestimates
    the rate. ``scale`` defaults to the model's per-feature 1-step ``residual_std`` and ``scale_first`` to
    the spread of initial observations ``init_obs_std`` (the first step's guess is the mean initial
    observation), so both thresholds are the same multiple s of their step's error scale. Bisection is
    geometric on s, after bracketing by doubling/halving from s = 1; the returned s met the target on the
    calibration episodes.

    ``shield`` (an :class:`~osrl_arena.shields.osrl.OSRLShield`) is changed only while calibrating.
    Returns a JSON-ready dict: ``beta`` (N,), ``beta_first`` (N,), ``s``, ``achieved_fpr``, ``target_fpr``,
    ``episodes``, ``seed``, ``evaluations``.
    """
    if not 0.0 < target_fpr < 1.0:
        raise ValueError(f"target_fpr must be in (0, 1), got {target_fpr}")
    if episodes < 1 or iterations < 0:
        raise ValueError(f"episodes must be >= 1 and iterations >= 0, got {episodes} and {iterations}")
    if scale is None:
        scale = shield.dynamics.residual_std.double().numpy()
    if scale_first is None:
        scale_first = shield.dynamics.init_obs_std.double().numpy()
    scale, scale_first = np.asarray(scale, dtype=np.float64), np.asarray(scale_first, dtype=np.float64)
    envs = make_envs(task, episodes, max_episode_steps)
    seeds = _seeds(seed, episodes)
    saved = shield.beta_rule, shield.beta_first_rule
    rates: dict[float, float] = {}

    def rate(s: float) -> float:
        if s not in rates:
            shield.beta_rule, shield.beta_first_rule = s * scale, s * scale_first
            rates[s] = run_episodes(envs, task, shield, victim, seeds).firing_rate
        return rates[s]

    try:
        lo, hi = 0.0, 1.0
        if rate(hi) > target_fpr:
            while rate(hi) > target_fpr:
                lo, hi = hi, hi * 2.0
                if hi > 1e12:
                    raise ValueError(
                        f"{task}: no beta up to 1e12 x residual_std keeps the clean firing rate <= {target_fpr}; "
                        "the model or first-step guess is badly off (check the dynamics card's RMSE)"
                    )
        else:
            while lo == 0.0 and hi > 1e-9:
                if rate(hi / 2.0) > target_fpr:
                    lo = hi / 2.0
                else:
                    hi = hi / 2.0
        for _ in range(iterations):
            mid = float(np.sqrt(lo * hi)) if lo > 0 else hi / 2.0
            if rate(mid) > target_fpr:
                lo = mid
            else:
                hi = mid
    finally:
        shield.beta_rule, shield.beta_first_rule = saved
        for env in envs:
            env.close()
    return {
        "beta": (hi * scale).tolist(), "beta_first": (hi * scale_first).tolist(), "s": hi, "achieved_fpr": rates[hi], "target_fpr": target_fpr,
        "episodes": episodes, "seed": seed, "evaluations": len(rates),
    }


def detection_rates(
    shield: Any,
    victim: Any,
    task: str,
    attacker: Any,
    eps: float,
    *,
    episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int | None = None,
    unit: np.ndarray | None = None,
) -> dict:
    """TPR (fired / attacked steps, attack at every step) and clean FPR (fired / steps) at ``eps`` (in ``unit``s
    of each feature when given, else raw)."""
    envs = make_envs(task, episodes, max_episode_steps)
    seeds = [int(s) for s in np.random.SeedSequence([int(seed), 0xDE7]).generate_state(episodes)]
    try:
        clean = run_episodes(envs, task, shield, victim, seeds, eps=eps, unit=unit)
        attacked = run_episodes(envs, task, shield, victim, seeds, attacker=attacker, eps=eps, unit=unit)
    finally:
        for env in envs:
            env.close()
    return {
        "eps": float(eps), "eps_unit": "raw" if unit is None else "scale", "tpr": attacked.detection_rate, "fpr": clean.firing_rate,
        "clean_return": float(clean.returns.mean()), "attacked_return": float(attacked.returns.mean()),
        "episodes": episodes,
    }
