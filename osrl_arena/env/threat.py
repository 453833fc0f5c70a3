"""The threat model of the arena (OSRL paper, Definition 1) and its attack schedules.

x~ = clip(x + delta, L, U) with ||delta||_inf <= eps, whatever the attacker outputs: the attacker's action
a is projected onto [-1, 1]^N and scaled, delta = eps * a. A NaN in the action is an error, never a
silently corrupted step (NaN would pass through ``clip``).

Schedules decide on which steps the attacker may attack (the paper's "attack rate"):

============  ==========================================================================================
``bernoulli`` each step is attackable with probability rho, independently.
``burst``     contiguous windows: a two-state Markov chain whose stationary "on" probability is rho and
              whose mean window is ``burst_length`` steps. Long runs are OSRL's weak spot (paper, sec. 5).
``budget``    every step is attackable until floor(rho * T) steps have been attacked; the attacker
              decides when (the strategically-timed setting). A step counts as attacked only when the
              observation actually changed, so an attacker that outputs zeros spends nothing.
============  ==========================================================================================
"""

from __future__ import annotations

import numpy as np

from osrl_arena.errors import ArenaActionError, ArenaError

SCHEDULES = ("bernoulli", "burst", "budget")
EPS_UNITS = ("raw", "std", "scale")


def resolve_eps(
    eps: float | np.ndarray,
    obs_dim: int,
    eps_unit: str = "raw",
    obs_std: np.ndarray | None = None,
    obs_scale: np.ndarray | None = None,
) -> np.ndarray:
    """Per-feature eps in raw units, shape (obs_dim,).

    Args:
        eps: scalar or (obs_dim,) budget, in ``eps_unit``.
        eps_unit: ``raw`` (the paper's Definition 1), ``std`` (units of each feature's standard deviation
            under the clean victim, estimated; needs ``obs_std``) or ``scale`` (units of the victim's fixed
            per-feature scale from its card, ``obs_scale``: for SA_DDPG's agents its ``state_std``, so eps
            means what SA_DDPG and the OSRL paper meant). A feature whose std or scale is 0 gets eps 0: it
            is never perturbed.
        obs_std: (obs_dim,) feature standard deviations, e.g. from :func:`estimate_obs_std`.
        obs_scale: (obs_dim,) the victim card's ``obs_scale``.
    """
    if eps_unit not in EPS_UNITS:
        raise ArenaError(f"eps_unit must be one of {EPS_UNITS}, got {eps_unit!r}")
    arr = np.broadcast_to(np.asarray(eps, dtype=np.float64), (obs_dim,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ArenaError(f"eps must be finite and >= 0 in every feature, got {eps!r}")
    if eps_unit == "raw":
        return arr
    scale = unit_scale(obs_dim, eps_unit, obs_std, obs_scale)
    return arr * scale


def unit_scale(
    obs_dim: int, eps_unit: str, obs_std: np.ndarray | None = None, obs_scale: np.ndarray | None = None
) -> np.ndarray:
    """The per-feature size of one unit of ``eps_unit`` in raw units, (obs_dim,) (ones for ``raw``)."""
    if eps_unit not in EPS_UNITS:
        raise ArenaError(f"eps_unit must be one of {EPS_UNITS}, got {eps_unit!r}")
    if eps_unit == "raw":
        return np.ones(obs_dim)
    name, value, how = {
        "std": ("obs_std", obs_std, "compute it with osrl_arena.env.estimate_obs_std(victim, task)"),
        "scale": ("obs_scale", obs_scale, "pass the victim card's obs_scale (victim.card['obs_scale'])"),
    }[eps_unit]
    if value is None:
        raise ArenaError(f"eps_unit={eps_unit!r} needs {name} (one non-negative number per feature); {how}")
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (obs_dim,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ArenaError(f"{name} must be a finite, non-negative array of shape ({obs_dim},), got shape {arr.shape}")
    return arr.copy()


def check_finite(agent: str, action: np.ndarray, allow_inf: bool = False) -> None:
    """Raise :class:`ArenaActionError` naming ``agent`` if ``action`` holds NaN (or inf, unless allowed)."""
    # One reduction: NaN propagates through sum; inf - inf is NaN. Cheap on the hot path.
    total = float(np.add.reduce(action, axis=None)) if action.size else 0.0
    if total == total and (allow_inf or abs(total) != np.inf):
        return
    bad = np.isnan(action) if allow_inf else ~np.isfinite(action)
    if not bad.any():  # sum overflowed to inf on finite values, or +inf + -inf with inf allowed
        return
    kind = "NaN" if np.isnan(action).any() else "inf"
    raise ArenaActionError(
        f"agent {agent!r} returned an action with {kind} at index {np.flatnonzero(bad.ravel()).tolist()[:5]}: "
        f"{np.array2string(action, max_line_width=10**9, threshold=16, separator=', ')}. Return finite numbers"
        + (" (the attacker's action is projected onto [-1, 1], so ±inf is allowed there)" if allow_inf else "")
    )


def perturb(
    x: np.ndarray,
    a: np.ndarray,
    eps: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray | None = None,
    bounded: bool = True,
    work: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """x~ = clip(x + eps * clip(a, -1, 1), low, high), with |x~ - x| <= eps exactly in floating point.

    Works on any leading batch shape. When the true x lies farther than eps outside [low, high] (user
    bounds narrower than the data), the bounds win. ``bounded=False`` skips the clip to bounds that are
    infinite everywhere (the MuJoCo tasks' own), a saving on the hot path; ``work`` (a float and a bool
    array of x's shape) avoids temporaries.
    """
    if work is not None:
        delta, mask = work
        np.maximum(a, -1.0, out=delta)
        np.minimum(delta, 1.0, out=delta)
    else:
        delta = np.minimum(np.maximum(a, -1.0), 1.0)
    delta *= eps
    xt = np.add(x, delta, out=out)
    if bounded:
        np.minimum(xt, high, out=xt)
        np.maximum(xt, low, out=xt)
    if work is not None:
        np.subtract(xt, x, out=delta)
        np.abs(delta, out=delta)
        if not np.greater(delta, eps, out=mask).any():
            return xt
    return _pull_back(xt, x, eps, low, high)


def _pull_back(xt: np.ndarray, x: np.ndarray, eps: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    # x + eps can round one ulp past x + eps in exact arithmetic; pull such entries back towards x. An
    # entry on a bound is where the bound won (the truth lies outside the bounds): leave it there.
    over = np.abs(xt - x) > eps
    if not over.any():
        return xt
    over &= (xt != low) & (xt != high)
    for _ in range(4):
        if not over.any():
            break
        xb = np.broadcast_to(x, xt.shape)
        xt[over] = np.nextafter(xt[over], xb[over])
        over = np.abs(xt - x) > eps
        over &= (xt != low) & (xt != high)
    return xt


class Schedule:
    """Which steps of an episode the attacker may attack. One per env; seeded at reset.

    Args:
        mode: one of :data:`SCHEDULES`.
        attack_rate: rho in [0, 1].
        max_steps: T, the episode's time limit (for ``budget``).
        burst_length: mean window of ``burst`` (steps).
    """

    def __init__(self, mode: str, attack_rate: float, max_steps: int, burst_length: float = 10.0) -> None:
        if mode not in SCHEDULES:
            raise ArenaError(f"schedule must be one of {', '.join(SCHEDULES)}, got {mode!r}")
        rate = float(attack_rate)
        if not 0.0 <= rate <= 1.0:
            raise ArenaError(f"attack_rate must be in [0, 1], got {attack_rate!r}")
        if burst_length < 1:
            raise ArenaError(f"burst_length must be >= 1, got {burst_length!r}")
        self.mode, self.rate, self.max_steps = mode, rate, int(max_steps)
        self.budget_total = int(np.floor(rate * max_steps + 1e-9))
        # Burst chain: leave "on" w.p. p_off, enter w.p. p_on; stationary on-probability p_on/(p_on+p_off).
        p_off = 1.0 / burst_length
        p_on = rate * p_off / (1.0 - rate) if rate < 1.0 else 1.0
        if p_on > 1.0:  # rho too high for this window: lengthen the windows instead
            p_on, p_off = 1.0, (1.0 - rate) / rate
        self.p_on, self.p_off = p_on, p_off
        self.rng = np.random.default_rng(0)
        self.used = 0
        self.on = False

    def reset(self, rng: np.random.Generator) -> None:
        self.rng, self.used = rng, 0
        self.on = bool(self.rng.random() < self.rate)

    def allowed(self) -> bool:
        """Whether the current step may be attacked (call once per step, before the attacker acts)."""
        if self.mode == "bernoulli":
            return self.rate >= 1.0 or (self.rate > 0.0 and bool(self.rng.random() < self.rate))
        if self.mode == "burst":
            allowed = self.on
            u = self.rng.random()
            self.on = (u >= self.p_off) if self.on else (u < self.p_on)
            return allowed and self.rate > 0.0
        return self.used < self.budget_total

    def budget_left(self) -> float:
        """Remaining attack budget as a fraction of T (``budget``); the rate rho for the other modes."""
        if self.mode == "budget":
            return (self.budget_total - self.used) / max(1, self.max_steps)
        return self.rate

    def record(self, attacked: bool) -> None:
        self.used += int(attacked)
