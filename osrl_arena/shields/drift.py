"""A drift-resistant OSRL shield: an anchored k-step roll-forward and a CUSUM on the 1-step residuals.

The plain OSRL shield (:class:`~osrl_arena.shields.osrl.OSRLShield`) is memoryless: it predicts
x^_t = f(y_{t-1}, a_{t-1}) from its own last output y and fires iff ``||(x~_t - x^_t) / beta|| > 1``. An
adaptive attacker (:class:`~osrl_arena.attacks.shield_aware.ShieldAware`) keeps every x~_t just inside that
ball: the shield never fires, passes x~_t on, and predicts the next step from it, so the hidden
perturbations walk the shield's roll-forward away from the truth by up to beta a step.

This shield keeps per-row memory (one row per env row of ``reset(seeds)``) and adds two tests:

* **Anchor.** The chain x'_t = f(x'_{t-1}, a_{t-1}) rolled forward from the last observation it trusted
  (the anchor) with the victim's actions since. At age j (steps since the anchor) it fires iff
  ``||(x~_t - x'_t) / (c * sigma_j)|| > 1`` (linf, or l2 for both ``l2`` and ``l2sq``), with ``sigma_j`` (N,) the RMS of the model's clean open-loop
  j-step error per feature and c one calibrated multiplier. Every k steps the chain re-anchors on x~_t if
  no test fired that step; otherwise it rolls on, up to ``max_age`` steps (then it re-anchors on x~_t
  anyway, so that a run of clean false alarms cannot lock the shield onto a drifting chain forever).
* **CUSUM.** On the 1-step score s_t = ``||(x~_t - x^_t) / beta_c||`` (``beta_c``: the 1-step threshold
  of the calibrated OSRL shield, in general the same as ``beta``): ``S_t = min(S_max, max(0, S_{t-1} +
  min(s_t, cap) - drift))``, firing while ``S_t > h``; S holds (no increment) on steps the 1-step test
  fired, whose residuals are that test's. A walk that keeps s_t near 1 every step adds about
  ``1 - drift`` a step and fires after about ``h / (1 - drift)`` steps; clean residuals (s_t mostly far
  below ``drift``) keep S near 0. ``S_max`` (default 2h) bounds how long S takes to fall back once an
  attack stops.

The 1-step test of OSRL (``||(x~_t - x^_t) / beta|| > 1``) is kept. When any test fires the shield outputs
the anchored prediction x'_t (clipped into [low, high], finite) instead of x~_t, so the victim and the next
step's 1-step prediction go on from the chain, not from the walked observations (``replace="projected"``:
the prediction projected onto [x~ - eps, x~ + eps], for models whose k-step roll-forward drifts farther
from the truth than eps, as on InvertedPendulum). (Replacing by x^_t on a
1-step alarm, as OSRL does, can lock the shield out: x^ then rolls on from its own output however far the
truth is, while the chain has re-anchored.)

First step (flag = 1): as OSRL (x^_0 is the model's mean initial observation, compared with ``beta_first``,
or unchecked with ``first_step="passthrough"``); the output y_0 becomes the anchor, S = 0.

One dynamics forward per step for all rows (the 1-step and the chain inputs stacked). Deterministic.
``predict(obs)`` is OSRL's 1-step prediction (pure), so the shield-aware attacker adapts to the 1-step test
it can see; ``step_predictions`` (pure) gives the 1-step and chain predictions of the next ``act``, which the
drift-aware attacker (:mod:`osrl_arena.attacks.drift_aware`) uses to stay inside every test; ``beta``, ``beta_first``, ``norm``, ``first_step`` are OSRL's.

Calibration (:func:`calibrate_drift`): on clean closed-loop episodes of the victim, ``sigma_j`` is the RMS
of the open-loop j-step residuals along the recorded trajectories, ``drift = (mean clean s + 1) / 2``
(halfway between the clean mean score and an attacker sitting on the 1-step threshold), h is the smallest
(geometric bisection) whose CUSUM alarm rate is <= target/2, then c the smallest whose CUSUM-or-anchor
alarm rate is <= target. The 1-step test's own clean alarms come on top (about its own target).

Version History (behaviour changes bump the presets of :mod:`osrl_arena.shields.presets`):

* v1: initial version.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from osrl_arena.dynamics.models import DynamicsModel
from osrl_arena.errors import ConfigError
from osrl_arena.shields.osrl import OSRLShield, exceed_score, model_forward

#: Floor of the anchor scale, raw units: a feature the model predicts exactly on clean data is still
#: compared at a tolerance float rounding cannot trip.
SIGMA_FLOOR = 1e-9


def _positive(name: str, value: Any, allow_inf: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number > 0, got {value!r}") from None
    if not (v > 0) or (not allow_inf and not np.isfinite(v)):
        raise ConfigError(f"{name} must be a {'' if allow_inf else 'finite '}number > 0, got {value!r}")
    return v


class DriftShield(OSRLShield):
    """OSRL plus an anchored k-step test and a CUSUM on the 1-step scores (see the module docstring).

    Args:
        dynamics, beta, norm, beta_first, first_step, task, name: as :class:`OSRLShield` (``beta`` may not be
            ``"calibrated"`` here: pass the card's calibrated beta as an array).
        k: re-anchor every k steps (on a step where no test fired).
        sigma: (K, N) clean RMS j-step error of the anchored chain for j = 1..K (K >= k), raw units.
        anchor_c: the anchor threshold multiplier c (inf: the anchor test is off).
        drift, h: the CUSUM's allowance and threshold (h inf: the CUSUM is off).
        beta_c: the CUSUM's scale, a number or (N,) (None: ``beta``).
        cap: each step adds at most ``cap`` to S (default 1: larger residuals are the 1-step test's).
        s_max: S is capped at ``s_max`` (None: 2h).
        max_age: the chain re-anchors after this many steps even when a test fires (None: K).
        replace: ``"prediction"`` (output the anchored prediction on an alarm) or ``"projected"`` (its
            projection onto the box [x~ - eps, x~ + eps], which holds the truth: per feature never farther
            from it than the prediction; the chain itself is not projected, so the tests are unchanged).

    After ``act``: ``detected`` (n,) (any test fired), ``fired_step``, ``fired_cusum``, ``fired_anchor``
    (n,) each, ``score`` (n,) (the 1-step ``||d / beta||``), ``cusum`` (n,) (S), ``age`` (n,).
    """

    def __init__(
        self,
        dynamics: DynamicsModel,
        beta: str | float | np.ndarray = "eps/2",
        norm: str = "linf",
        *,
        k: int = 10,
        sigma: Any,
        anchor_c: float,
        drift: float,
        h: float,
        beta_c: float | np.ndarray | None = None,
        cap: float = 1.0,
        s_max: float | None = None,
        max_age: int | None = None,
        beta_first: float | np.ndarray | str | None = None,
        first_step: str = "mean",
        replace: str = "prediction",
        task: str | None = None,
        name: str = "osrl-drift",
    ) -> None:
        if isinstance(beta, str) and beta == "calibrated":
            raise ConfigError("DriftShield: beta='calibrated' is not supported; pass the calibrated beta (a number or (N,) array)")
        super().__init__(
            dynamics, beta, norm, beta_first=beta_first, first_step=first_step, replace=replace, task=task, name=name
        )
        if isinstance(k, (bool, np.bool_)) or int(k) != k or k < 1:
            raise ConfigError(f"k must be an integer >= 1, got {k!r}")
        self.k = int(k)
        try:
            sig = np.array(sigma, dtype=np.float64, ndmin=2)
        except (TypeError, ValueError):
            raise ConfigError(f"sigma must be a (K, N) array of numbers, got {type(sigma).__name__}") from None
        if sig.ndim != 2 or sig.shape[0] < self.k or sig.shape[1] != dynamics.obs_dim:
            raise ConfigError(
                f"sigma must have shape (K >= k = {self.k}, N = {dynamics.obs_dim}), got {sig.shape}"
            )
        if not (np.isfinite(sig).all() and (sig >= 0).all()):
            raise ConfigError("sigma must be finite and >= 0")
        self.sigma = np.maximum(sig, SIGMA_FLOOR)
        self.max_age = sig.shape[0] if max_age is None else int(max_age)
        if not self.k <= self.max_age <= sig.shape[0]:
            raise ConfigError(f"max_age must be in [k = {self.k}, K = {sig.shape[0]}], got {max_age!r}")
        self.anchor_c = _positive("anchor_c", anchor_c, allow_inf=True)
        self.h = _positive("h", h, allow_inf=True)
        try:
            self.drift = float(drift)
        except (TypeError, ValueError):
            raise ConfigError(f"drift must be a finite number >= 0, got {drift!r}") from None
        if not (np.isfinite(self.drift) and self.drift >= 0):
            raise ConfigError(f"drift must be a finite number >= 0, got {drift!r}")
        self.cap = _positive("cap", cap)
        self.s_max = 2.0 * self.h if s_max is None else _positive("s_max", s_max, allow_inf=True)
        if self.s_max < self.h:
            raise ConfigError(f"s_max must be >= h = {self.h}, got {s_max!r}")
        if beta_c is not None:
            b = np.asarray(beta_c, dtype=np.float64)
            if b.ndim not in (0, 1) or (b.ndim == 1 and b.shape != (dynamics.obs_dim,)) or not np.all(b > 0):
                raise ConfigError(f"beta_c must be a number or ({dynamics.obs_dim},) array, all > 0, got {beta_c!r}")
        self.beta_c_rule = beta_c
        self._rows = 0
        self._chain = np.zeros((0, dynamics.obs_dim))
        self._age = np.zeros(0, dtype=np.int64)
        self._S = np.zeros(0)
        self.fired_step = self.fired_cusum = self.fired_anchor = np.zeros(0, dtype=bool)
        self.cusum = np.zeros(0)
        self.age = np.zeros(0, dtype=np.int64)
        #: When a list, ``act`` appends (x~, last action, first, 1-step score s in beta_c units) per call.
        self.trace: list[tuple[np.ndarray, ...]] | None = None

    # ------------------------------------------------------------------------------------------ memory

    def reset(self, seeds: Any) -> None:
        super().reset(seeds)
        n = len(self.rngs)
        self._rows = n
        self._chain = np.zeros((n, self.dynamics.obs_dim))
        self._age = np.zeros(n, dtype=np.int64)
        self._S = np.zeros(n)

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        super().reset_rows(rows, seeds)
        rows = np.asarray(rows, dtype=np.int64)
        self._chain[rows], self._age[rows], self._S[rows] = 0.0, 0, 0.0

    @property
    def anchor_norm(self) -> str:
        """The anchor test's norm: the shield's, except ``l2`` for ``l2sq`` (its scale ``c * sigma_j`` is an RMS
        error, a radius: ``sum (d / (c sigma))^2 > 1`` is the l2 test ``||d / (c sigma)|| > 1``)."""
        return "l2" if self.norm == "l2sq" else self.norm

    def _beta_c(self) -> np.ndarray:
        n = self._spec().obs_dim
        rule = self.beta if self.beta_c_rule is None else self.beta_c_rule
        return np.broadcast_to(np.asarray(rule, dtype=np.float64), (n,))

    @torch.no_grad()
    def step_predictions(self, last: np.ndarray, act: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 1-step prediction x^_t and the chain's prediction x'_t (each (n, N)) the next ``act`` compares x~_t with.

        ``last`` (n, N): the shield's last outputs, ``act`` (n, M): the victim's last actions (finite, in the
        action bounds), ``first`` (n,): first-step rows. Pure (reads the chain, changes no state), so an
        adaptive attacker holding this shield gets the very bits ``act`` will compute
        (:class:`~osrl_arena.attacks.drift_aware.DriftAware`).
        """
        n = len(first)
        last = self._clip(np.asarray(last, dtype=np.float64))
        # One blocked forward for all rows: the 1-step inputs (last output) and the chains.
        inputs = np.concatenate([last, self._clip(self._chain)])
        acts = np.concatenate([act, act])
        pred = model_forward(
            self.dynamics, inputs, acts,
            row_ids=np.r_[np.arange(n), np.arange(n)],  # each row's 1-step and chain inputs at its own position
        )
        pred = self._clip(pred)
        xhat, chain = pred[:n], pred[n:]
        if first.any():
            init = self._clip(self.dynamics.init_obs_mean.double().numpy()[None])[0]
            xhat[first] = init
            chain[first] = init
        return xhat, chain

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        obs = self._shield_obs(obs)
        n = obs.shape[0]
        if n != self._rows:
            raise RuntimeError(
                f"shield {self.name!r} keeps memory per row: it was reset for {self._rows} rows but got a batch of "
                f"{n}; call reset(seeds) with one seed per row"
            )
        x_tilde = np.asarray(spec.perturbed_obs(obs))
        first = spec.first_step(obs)
        last = np.asarray(spec.shield_last_output(obs), dtype=np.float64)
        act = np.asarray(spec.victim_last_action(obs), dtype=np.float64)
        act = np.clip(np.nan_to_num(act, nan=0.0), spec.act_low, spec.act_high)
        xhat, chain = self.step_predictions(last, act, first)
        with np.errstate(over="ignore", invalid="ignore"):  # hostile x~ (inf, 1e300): exceed_score scores it inf
            diff = x_tilde - xhat
            diff_chain = x_tilde - chain
        score = exceed_score(diff, self._beta(first), self.norm)
        fire_step = score > 1.0
        if self.first_step == "passthrough":
            fire_step &= ~first
        s_c = exceed_score(diff, self._beta_c(), self.norm)
        age = np.where(first, 0, self._age + 1)
        # Steps the 1-step test caught are its business (their output is x^): S holds there, so a clean
        # 1-step false alarm, which may cascade for a few steps as in OSRL, does not also charge the CUSUM.
        inc = np.where(fire_step, 0.0, np.minimum(s_c, self.cap) - self.drift)
        S = np.where(first, 0.0, np.clip(self._S + inc, 0.0, self.s_max))
        fire_cusum = (S > self.h) & ~first
        if np.isfinite(self.anchor_c):
            scale = self.anchor_c * self.sigma[np.clip(age, 1, self.max_age) - 1]
            fire_anchor = (exceed_score(diff_chain, scale, self.anchor_norm) > 1.0) & ~first
        else:
            fire_anchor = np.zeros(n, dtype=bool)
        fire = fire_step | fire_cusum | fire_anchor
        out = np.where(fire[:, None], chain, x_tilde)
        if self.replace == "projected":  # the truth is in the eps-box around x~: never farther from it per feature
            eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), x_tilde.shape)
            ok = np.isfinite(x_tilde)
            with np.errstate(over="ignore", invalid="ignore"):
                lo, hi = np.where(ok, x_tilde - eps, -np.inf), np.where(ok, x_tilde + eps, np.inf)
            out = np.where(fire[:, None], np.clip(out, lo, hi), out)
        out = self._clip(out)
        # Memory: every k steps re-anchor on x~ if neither drift test fired (the 1-step test may have: after an
        # alarm x^ follows the chain, whose k-step error can exceed the 1-step beta: that is the anchor test's
        # call), and after max_age whatever fired (so that clean alarms cannot lock the chain away for good).
        trusted = self._clip(x_tilde)
        reanchor = first | ((age >= self.k) & ~(fire_cusum | fire_anchor)) | (age >= self.max_age)
        self._chain = np.where(reanchor[:, None], np.where(first[:, None], out, trusted), chain)
        self._age = np.where(reanchor, 0, age)
        self._S = S
        if self.trace is not None:
            self.trace.append((x_tilde.copy(), act.copy(), first.copy(), s_c.copy()))
        self.detected, self.score = fire, score
        self.fired_step, self.fired_cusum, self.fired_anchor = fire_step, fire_cusum, fire_anchor
        self.cusum, self.age = S, age
        return out


# ---------------------------------------------------------------------------------------- calibration


def drift_calibration_key(norm: str, first_step: str, k: int, target_fpr: float) -> str:
    """Where a dynamics card keeps a drift calibration (under ``calibration``, beside OSRL's beta)."""
    return f"drift:norm={norm},first_step={first_step},k={int(k)},target_fpr={target_fpr:g}"


def rollout_sigma(dynamics: DynamicsModel, trace: list[tuple[np.ndarray, ...]], valid: np.ndarray, horizon: int) -> np.ndarray:
    """(horizon, N) RMS per feature of the open-loop j-step errors (j = 1..horizon) along clean trajectories.

    ``trace``: per step t the shield's (x_t, a_{t-1}, first, ...) for E rows; ``valid`` (E, T) the real steps.
    """
    T = len(trace)
    X = np.stack([tr[0] for tr in trace], axis=1)  # (E, T, N)
    A = np.stack([tr[1] for tr in trace], axis=1)  # (E, T, M): A[:, t] = a_{t-1}
    valid = valid[:, :T]
    E, _, N = X.shape
    sq, cnt = np.zeros((horizon, N)), np.zeros(horizon)
    z = X.copy()
    with torch.no_grad():
        for j in range(1, horizon + 1):
            if T - j <= 0:
                break
            # z[:, t] = the j-step prediction of x_{t+j} from x_t
            nxt = dynamics.predict(
                torch.as_tensor(z[:, : T - j].reshape(-1, N), dtype=dynamics.dtype),
                torch.as_tensor(A[:, j:].reshape(-1, A.shape[2]), dtype=dynamics.dtype),
            ).double().numpy().reshape(E, T - j, N)
            z = nxt
            ok = valid[:, j:]
            err = np.where(ok[..., None], z - X[:, j:], 0.0)
            sq[j - 1] = np.square(err).sum(axis=(0, 1))
            cnt[j - 1] = ok.sum()
    sigma = np.sqrt(sq / np.maximum(cnt, 1)[:, None])
    for j in range(1, horizon):  # horizons without data: carry the last one
        if cnt[j] == 0:
            sigma[j] = sigma[j - 1]
    return sigma


def calibrate_drift(
    shield: DriftShield,
    victim: Any,
    task: str,
    target_fpr: float = 0.01,
    *,
    episodes: int = 20,
    seed: int = 0,
    iterations: int = 8,
    max_episode_steps: int | None = None,
    eps: float | np.ndarray | None = None,
    unit: np.ndarray | None = None,
) -> dict:
    """Calibrate ``sigma``, ``drift``, ``h`` and ``anchor_c`` of ``shield`` on clean closed-loop episodes.

    See the module docstring for the rule. ``shield`` keeps the result (its ``sigma``, ``drift``, ``h``,
    ``anchor_c``, ``s_max`` are set); returns a JSON-ready dict with them and the achieved rates
    (``cusum_fpr``: steps where the CUSUM fired / steps; ``drift_fpr``: CUSUM or anchor; ``total_fpr``: any
    test, the 1-step one included).
    """
    from osrl_arena.shields.loop import _seeds, close_arenas, make_arenas, run_episodes

    if not 0.0 < target_fpr < 1.0:
        raise ConfigError(f"target_fpr must be in (0, 1), got {target_fpr}")
    arenas = make_arenas(task, episodes, eps=eps, unit=unit, max_episode_steps=max_episode_steps)
    seeds = _seeds(seed, episodes)
    evaluations = 0

    def run(h: float, c: float) -> dict:
        nonlocal evaluations
        evaluations += 1
        shield.h, shield.s_max, shield.anchor_c = h, 2.0 * h, c
        flags: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        shield.trace = []
        orig_act = shield.act

        # Episode e is batch row e (run_episodes), so the first ``episodes`` rows of every capture are theirs.
        def act(obs: np.ndarray) -> np.ndarray:
            out = orig_act(obs)
            flags.append(tuple(f[:episodes].copy() for f in (shield.fired_cusum, shield.fired_anchor, shield.detected)))
            return out

        shield.act = act  # type: ignore[method-assign]
        try:
            res = run_episodes(arenas, shield, victim, seeds)
        finally:
            del shield.act
        trace = [tuple(x[:episodes] for x in step) for step in shield.trace]
        shield.trace = None
        T = len(flags)
        valid = res.valid[:, :T]
        cus = np.stack([f[0] for f in flags], axis=1) & valid
        anc = np.stack([f[1] for f in flags], axis=1) & valid
        anyf = np.stack([f[2] for f in flags], axis=1) & valid
        steps = max(int(valid.sum()), 1)
        return {
            "cusum": cus.sum() / steps, "drift": (cus | anc).sum() / steps, "total": anyf.sum() / steps,
            "trace": trace, "valid": valid,
        }

    def bisect(rate, target: float) -> float:
        """The smallest x found (geometric bisection from 1) with rate(x) <= target."""
        lo, hi = 0.0, 1.0
        if rate(hi) > target:
            while rate(hi) > target:
                lo, hi = hi, hi * 2.0
                if hi > 1e9:
                    raise ConfigError(f"{task}: no threshold up to 1e9 keeps the clean alarm rate <= {target}")
        else:
            while lo == 0.0 and hi > 1e-6:
                if rate(hi / 2.0) > target:
                    lo = hi / 2.0
                else:
                    hi /= 2.0
        for _ in range(iterations):
            mid = float(np.sqrt(lo * hi)) if lo > 0 else hi / 2.0
            if rate(mid) > target:
                lo = mid
            else:
                hi = mid
        return hi

    try:
        # 1. drift tests off: the clean 1-step scores and trajectories.
        base = run(np.inf, np.inf)
        trace, valid = base["trace"], base["valid"]
        s = np.stack([tr[3] for tr in trace], axis=1)
        first = np.stack([tr[2] for tr in trace], axis=1)
        mask = valid & ~first
        mean_s = float(np.minimum(s[mask], shield.cap).mean())
        shield.drift = (mean_s + 1.0) / 2.0
        shield.sigma = np.maximum(rollout_sigma(shield.dynamics, trace, valid, shield.sigma.shape[0]), SIGMA_FLOOR)
        # 2. h for the CUSUM alone at target/2, 3. c with the CUSUM on at target.
        cache_h: dict[float, float] = {}
        h = bisect(lambda x: cache_h.setdefault(x, run(x, np.inf)["cusum"]), target_fpr / 2.0)
        cache_c: dict[float, float] = {}
        c = bisect(lambda x: cache_c.setdefault(x, run(h, x)["drift"]), target_fpr)
        final = run(h, c)
    finally:
        close_arenas(arenas)
        shield.trace = None
    shield.h, shield.s_max, shield.anchor_c = h, 2.0 * h, c
    return {
        "k": shield.k, "max_age": shield.max_age, "sigma": shield.sigma.tolist(), "drift": shield.drift, "h": h,
        "s_max": 2.0 * h, "cap": shield.cap, "anchor_c": c, "mean_clean_score": mean_s,
        "beta_c": np.broadcast_to(np.asarray(shield.beta_c_rule if shield.beta_c_rule is not None else shield.beta, dtype=float), (shield.dynamics.obs_dim,)).tolist(),
        "cusum_fpr": float(final["cusum"]), "drift_fpr": float(final["drift"]), "total_fpr": float(final["total"]),
        "target_fpr": target_fpr, "episodes": episodes, "seed": seed, "evaluations": evaluations,
    }
