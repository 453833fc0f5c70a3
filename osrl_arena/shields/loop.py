"""Clean and attacked closed-loop episodes for calibrating and checking shields, played in the arena.

:func:`run_episodes` plays them through the arena's lockstep driver (:func:`osrl_arena.env.batch.play_batch`),
so calibration and detection figures come from the same threat model as tournaments: every step attacked
(``attack_rate=1``) or none, eps in the task's raw units or in a victim card's ``obs_scale`` units. Its
seeding is its own: episode ``e`` starts as ``gymnasium.make(task).reset(seed=seeds[e])`` and sits at batch
row ``e``; the agents' row ``e`` is seeded from ``seeds`` as a whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from osrl_arena.agents import NoAttack
from osrl_arena.env.arena import ArenaEnv
from osrl_arena.env.batch import play_batch
from osrl_arena.env.tasks import TASKS


@dataclass(frozen=True)
class LoopResult:
    """Per-step outcomes of lockstep episodes; arrays are (E, T) with ``valid`` marking real steps.

    Attributes:
        fired: the shield changed the observation (the arena's ``detected``).
        attacked: the attacker changed the observation (the arena's ``attacked``).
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


def make_arenas(
    task: str,
    n: int,
    *,
    eps: float | np.ndarray | None = None,
    unit: np.ndarray | None = None,
    max_episode_steps: int | None = None,
) -> list[ArenaEnv]:
    """``n`` arenas of ``task`` attacked at every step, for :func:`run_episodes`.

    ``eps`` (default: the task's small paper eps, 0 for a task the arena does not list) is raw, or with
    ``unit`` (a victim card's ``obs_scale``) in those units; it scales the attacker's action and enters the
    spec, hence the shield's eps-dependent rules (beta = eps/2, projection).
    """
    if eps is None:
        eps = TASKS[task].small_eps if task in TASKS else 0.0
    kwargs: dict[str, Any] = {"task": task, "eps": eps, "attack_rate": 1.0, "max_episode_steps": max_episode_steps}
    if unit is not None:
        kwargs.update(eps_unit="scale", obs_scale=np.asarray(unit, dtype=np.float64))
    return [ArenaEnv(**kwargs) for _ in range(n)]


def close_arenas(arenas: Sequence[ArenaEnv]) -> None:
    for arena in arenas:
        arena.close()


def run_episodes(
    arenas: Sequence[ArenaEnv], shield: Any, victim: Any, seeds: Sequence[int], *, attacker: Any = None
) -> LoopResult:
    """Play one episode per arena in lockstep (see the module docstring for the seeding); no ``attacker``
    means no attack. The agents are set up afresh, so a rule changed since the last call (a calibration's
    beta) takes effect."""
    n = len(arenas)
    if len(seeds) != n:
        raise ValueError(f"one seed per arena expected: {n} arenas, got {len(seeds)} seeds")
    attacker = NoAttack() if attacker is None else attacker
    for agent in (attacker, shield, victim):
        agent.setup(arenas[0].spec)
    agent_seeds = [int(s) for s in np.random.SeedSequence([int(s) for s in seeds]).generate_state(n)]
    overrides = [{"task": int(s), "attacker": a, "shield": a, "victim": a} for s, a in zip(seeds, agent_seeds)]
    records = play_batch(
        attacker, shield, victim, list(range(n)), arenas=arenas,
        record_trajectory=True, seed_overrides=overrides,
    )
    t_max = arenas[0].spec.max_episode_steps
    fired = np.zeros((n, t_max), dtype=bool)
    attacked = np.zeros((n, t_max), dtype=bool)
    valid = np.zeros((n, t_max), dtype=bool)
    for e, rec in enumerate(records):
        traj = rec.trajectory
        assert traj is not None
        fired[e, : rec.length] = traj["detected"]
        attacked[e, : rec.length] = traj["attacked"]
        valid[e, : rec.length] = True
    return LoopResult(
        fired, attacked, valid, np.array([r.return_ for r in records]), np.array([r.length for r in records], dtype=np.int64)
    )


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
    observation), so both thresholds are the same multiple s of their step's error scale (squared for an
    ``l2sq`` shield, whose beta bounds a squared residual: it fires where the l2 shield of threshold
    ``sqrt(s)`` times those scales does). Bisection is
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
    # Both scales are error sizes (radii); an l2sq shield's beta bounds a squared residual: square them.
    from osrl_arena.shields.osrl import score_radii_inverse

    norm = getattr(shield, "norm", "linf")
    if scale is None:
        scale = score_radii_inverse(shield.dynamics.residual_std.double().numpy(), norm)
    if scale_first is None:
        scale_first = score_radii_inverse(shield.dynamics.init_obs_std.double().numpy(), norm)
    scale, scale_first = np.asarray(scale, dtype=np.float64), np.asarray(scale_first, dtype=np.float64)
    arenas = make_arenas(task, episodes, max_episode_steps=max_episode_steps)
    seeds = _seeds(seed, episodes)
    saved = shield.beta_rule, shield.beta_first_rule
    rates: dict[float, float] = {}

    def rate(s: float) -> float:
        if s not in rates:
            shield.beta_rule, shield.beta_first_rule = s * scale, s * scale_first
            rates[s] = run_episodes(arenas, shield, victim, seeds).firing_rate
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
        close_arenas(arenas)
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
    arenas = make_arenas(task, episodes, eps=eps, unit=unit, max_episode_steps=max_episode_steps)
    seeds = [int(s) for s in np.random.SeedSequence([int(seed), 0xDE7]).generate_state(episodes)]
    try:
        clean = run_episodes(arenas, shield, victim, seeds)
        attacked = run_episodes(arenas, shield, victim, seeds, attacker=attacker)
    finally:
        close_arenas(arenas)
    return {
        "eps": float(eps), "eps_unit": "raw" if unit is None else "scale", "tpr": attacked.detection_rate, "fpr": clean.firing_rate,
        "clean_return": float(clean.returns.mean()), "attacked_return": float(attacked.returns.mean()),
        "episodes": episodes,
    }
