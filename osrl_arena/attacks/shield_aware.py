"""Shield-aware attack: PGD that never trips an OSRL shield's detector (an adaptive attack).

The OSRL shield (:class:`osrl_arena.shields.osrl.OSRLShield`) predicts ``x^_t = f(y_{t-1}, u_{t-1})`` from
its last output ``y`` and the victim's last action ``u``, and fires -- replaces the perceived ``x~_t`` by
its prediction -- iff its score of ``x~_t - x^_t`` exceeds 1 (:func:`~osrl_arena.shields.osrl.exceed_score`:
``linf``, ``l2`` or ``l2sq``; beta a scalar or per feature).
An attacker that knows this keeps ``x~_t`` inside that ball: the shield passes ``x~_t`` on untouched and
the damage lands.

Each step, per row:

1. ``x^``: with an ``OSRLShield`` (anything with ``predict(shield_obs)``), the shield's own prediction for
   the shield observation ``[x~, y, u, first]`` the arena will show it (``x~`` does not enter it), so the
   first-step rule (``first_step="mean"``: the data's mean initial observation, compared with
   ``beta_first``; ``"passthrough"``: unchecked) is the shield's. A shield with only
   ``dynamics.predict(obs, act)`` is assumed to pass first steps through. ``y`` and ``u`` are what
   :meth:`ShieldAware.observe` tracked; a row's first step is ``t/T == 0`` in its observation (or nothing
   tracked since ``reset``).
2. Feasible set = eps-ball around ``x`` ∩ bounds ∩ the shield's ball around ``x^`` (shrunk by ``margin``).
   ``linf``: a box; projection = clip. ``l2`` and ``l2sq`` (an ellipsoid of radii
   :func:`~osrl_arena.shields.osrl.score_radii`: beta, or sqrt(beta) for ``l2sq``): projection = clip to the
   eps-box, then retraction along the segment toward the box point nearest ``x^`` (feasible; not the
   Euclidean projection). Empty set: the
   row is not attacked (0) -- the shield would fire whatever the attacker did. Unchecked rows: plain PGD.
3. PGD (:func:`osrl_arena.attacks.common.projected_ascent`, step ``eps / steps``) from a uniform random
   start in the set, keeping the best point by the objective (``action`` by default, or ``critic``).

Margin: ``|x~ - x^| <= beta - margin * (beta + |x^|)`` per feature (linf), or
``||(x~ - x^) / beta||_2 <= 1 - margin * (1 + max|x^| / min beta)`` (l2), so float rounding in the
shield's own arithmetic cannot tip a row over. Rows whose checked beta has a zero entry are not attacked
under l2 (the only feasible value there is ``x^`` itself).

Reads of the shield at every step (it may calibrate beta in ``setup``): ``beta``, ``beta_first``
(optional), ``norm``, ``first_step`` (optional), ``unsure`` (optional: with ``"pass"``, the rows of
``unreliable(shield_obs)`` are unchecked, plain PGD). Needs from the arena: ``observe(info)`` after the victim's
turn with ``info["shielded_obs"]`` (n, N) and ``info["victim_action"]`` (n, M) (the arena's infos).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from osrl_arena.attacks.common import (
    GradientAttack,
    ball_box,
    finalize,
    projected_ascent,
    random_start,
    repair,
    split_attacker_obs,
)
from osrl_arena.errors import ArenaError, ConfigError
from osrl_arena.rows import blocked
from osrl_arena.shields.osrl import NORMS, score_radii



#: The adaptive attackers that stay inside a shield's tests, by registered name (their classes' modules).
_BOX_ATTACKS = {"shield-aware": "osrl_arena.attacks.shield_aware:ShieldAware", "drift-aware": "osrl_arena.attacks.drift_aware:DriftAware"}


def make_shield_aware(victim: Any, shield: Any, variant: str = "shield-aware", **kw: Any) -> Any:
    """The adaptive attacker ``variant`` (``shield-aware`` or ``drift-aware``) for ``shield``: against an OSRL
    shield :class:`ShieldAware` (inside its beta-ball) or :class:`~osrl_arena.attacks.drift_aware.DriftAware`
    (inside every test of a drift shield); against a learned shield, which has no test to stay inside, both are
    :class:`~osrl_arena.attacks.through_shield.ThroughShield` (PGD through its policy)."""
    import importlib

    from osrl_arena.shields.learned import LearnedShield

    if isinstance(shield, LearnedShield):
        from osrl_arena.attacks.through_shield import ThroughShield

        box_only = sorted(set(kw) - {"objective", "steps", "step_size"})
        if box_only:
            raise ConfigError(f"{variant} against a learned shield is PGD through its policy: {box_only} apply only to "
                              "an OSRL shield's tests")
        attacker = ThroughShield(victim, shield, **kw)
        attacker.name = variant
        return attacker
    module, _, cls = _BOX_ATTACKS[variant].partition(":")
    return getattr(importlib.import_module(module), cls)(victim, shield, **kw)


class ShieldAware(GradientAttack):
    """``ShieldAware(victim, shield, objective="action", steps=10, step_size=None, margin=1e-5)``."""

    name = "shield-aware"

    def __init__(
        self,
        victim: Any,
        shield: Any,
        objective: str = "action",
        steps: int = 10,
        step_size: float | None = None,
        margin: float = 1e-5,
    ) -> None:
        super().__init__(victim, objective)
        has_predict = callable(getattr(shield, "predict", None))
        # Against no shield (passthrough) there is no detector to stay under: the attack is plain PGD with
        # the same objective, so a tournament can put this attacker against every shield.
        self.unshielded = getattr(shield, "role", None) == "shield" and shield.__class__.__name__ == "Passthrough"
        if self.unshielded:
            pass
        elif not has_predict and not callable(getattr(getattr(shield, "dynamics", None), "predict", None)):
            raise ConfigError(
                f"shield-aware needs an OSRL-like shield with predict(shield_obs) or dynamics.predict(obs, act), "
                f"got {type(shield).__name__}; pass shield=OSRLShield(...)"
            )
        elif not hasattr(shield, "beta") or not hasattr(shield, "norm"):
            raise ConfigError(f"shield-aware needs the shield's `beta` and `norm`; {type(shield).__name__} lacks them")
        if int(steps) != steps or steps < 1:
            raise ConfigError(f"steps must be an integer >= 1, got {steps!r}")
        if step_size is not None and not step_size > 0:
            raise ConfigError(f"step_size must be > 0 (in units of eps), got {step_size!r}")
        if not 0 <= margin < 0.5:
            raise ConfigError(f"margin must be in [0, 0.5), got {margin!r}")
        self.shield = shield
        self.steps = int(steps)
        self.step_size = 1.0 / self.steps if step_size is None else float(step_size)
        self.margin = float(margin)
        self._last_output: np.ndarray | None = None
        self._last_action: np.ndarray | None = None

    # ---------------------------------------------------------------------------------- tracking

    def reset(self, seeds: Any) -> None:
        super().reset(seeds)
        self._last_output = self._last_action = None

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        super().reset_rows(rows, seeds)
        if self._last_output is not None and self._last_action is not None:
            rows = np.asarray(rows, dtype=np.int64)
            self._last_output[rows], self._last_action[rows] = 0.0, 0.0

    def observe(self, info: dict[str, Any]) -> None:
        """Track the shield's output and the victim's action of this step (batched arrays)."""
        spec = self._spec()
        try:
            out = np.array(info["shielded_obs"], dtype=np.float64, ndmin=2)
            act = np.array(info["victim_action"], dtype=np.float64, ndmin=2)
        except KeyError as err:
            raise ArenaError(
                f"ShieldAware.observe needs info[{err.args[0]!r}]: the arena must pass 'shielded_obs' (n, N) and "
                "'victim_action' (n, M) after the victim's turn"
            ) from err
        n = len(self.rngs)
        if out.shape != (n, spec.obs_dim) or act.shape != (n, spec.act_dim):
            raise ArenaError(
                f"ShieldAware.observe expected shielded_obs ({n}, {spec.obs_dim}) and victim_action "
                f"({n}, {spec.act_dim}) for the {n} rows it was reset for, got {out.shape} and {act.shape}"
            )
        self._last_output, self._last_action = out, act

    def predictions(self, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shield's prediction ``x^`` (n, N) (NaN rows: unchecked) and its beta per row (n, N)."""
        spec = self._spec()
        n, dim = len(first), spec.obs_dim
        if self.unshielded:
            return np.full((n, dim), np.nan), np.full((n, dim), np.inf)
        if self._last_output is None:
            first = np.ones(n, dtype=bool)
            last_out, last_act = np.zeros((n, dim)), np.zeros((n, spec.act_dim))
        else:
            last_out, last_act = self._last_output, self._last_action
        beta = np.broadcast_to(np.asarray(self.shield.beta, dtype=np.float64), (dim,))
        beta_first = getattr(self.shield, "beta_first", None)
        beta_first = beta if beta_first is None else np.broadcast_to(np.asarray(beta_first, dtype=np.float64), (dim,))
        betas = np.where(first[:, None], beta_first, beta)
        if callable(getattr(self.shield, "predict", None)):
            shield_obs = np.column_stack([np.zeros((n, dim)), last_out, last_act, first.astype(np.float64)])
            xhat = np.array(self.shield.predict(shield_obs), dtype=np.float64)
            unchecked = first if getattr(self.shield, "first_step", "mean") == "passthrough" else np.zeros(n, bool)
            if getattr(self.shield, "unsure", "check") == "pass":  # rows the shield does not test (its model is unsure)
                unchecked = unchecked | (self.shield.unreliable(shield_obs) & ~first)
        else:
            dyn = self.shield.dynamics
            with torch.no_grad():
                pred = blocked(dyn.predict, torch.as_tensor(last_out, dtype=torch.float32), torch.as_tensor(last_act, dtype=torch.float32))
            xhat = pred.detach().double().cpu().numpy() if torch.is_tensor(pred) else np.array(pred, dtype=np.float64)
            unchecked = first
        if xhat.shape != (n, dim):
            raise ArenaError(f"the shield's prediction has shape {xhat.shape}, expected ({n}, {dim})")
        xhat[unchecked] = np.nan
        return xhat, betas

    # ---------------------------------------------------------------------------------------- act

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        u = self.draw(x.shape[0])
        norm = "linf" if self.unshielded else str(self.shield.norm)
        if norm not in NORMS:
            raise ConfigError(f"shield.norm must be one of {NORMS}, got {norm!r}")
        first = np.asarray(obs, dtype=np.float64)[:, spec.obs_dim] == 0.0  # t/T == 0
        xhat, beta = self.predictions(first)
        if norm == "l2sq":  # sum d^2 / beta <= 1 is the ellipsoid of radii sqrt(beta): the l2 test's region
            beta, norm = score_radii(beta, "l2sq"), "l2"
        a = np.zeros_like(x)
        rows = np.nonzero(allowed & np.isfinite(x).all(axis=1))[0]
        if len(rows):
            a[rows] = self._attack(x[rows], xhat[rows], beta[rows], u[rows], norm, row_ids=rows)
        return finalize(a, x, spec)

    def _attack(
        self, x: np.ndarray, xhat: np.ndarray, beta: np.ndarray, u: np.ndarray, norm: str, row_ids: np.ndarray
    ) -> np.ndarray:
        """Perturbations (R, N) of attackable rows given the predictions (NaN rows: unchecked), betas (R, N);
        ``row_ids``: the rows' positions in the batch."""
        spec = self._spec()
        eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), (spec.obs_dim,))
        pos = eps > 0
        safe_eps = np.where(pos, eps, 1.0)
        lo, hi = ball_box(x, spec)
        checked = np.isfinite(xhat).all(axis=1)
        xh = np.where(checked[:, None], xhat, x)  # unchecked rows: any centre, infinite radius
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            if norm == "linf":
                b_eff = np.where(checked[:, None], beta - self.margin * (beta + np.abs(xh)), np.inf)
                lo = np.where(pos, np.maximum(lo, (xh - b_eff - x) / safe_eps), lo)
                hi = np.where(pos, np.minimum(hi, (xh + b_eff - x) / safe_eps), hi)
                ok = (lo <= hi).all(axis=1) & (pos | (np.abs(x - xh) <= b_eff)).all(axis=1)
                anchor, anchor_ok = repair(np.where(ok[:, None], 0.5 * (lo + hi), 0.0), x, spec)
                ok &= anchor_ok & (np.abs(x + eps * anchor - xh) <= b_eff).all(axis=1)
            else:
                positive = (beta > 0).all(axis=1)
                w = np.where(positive[:, None], 1.0 / np.where(beta > 0, beta, 1.0), 0.0)  # test: ||(x~ - x^) w||_2 <= 1
                r = 1.0 - self.margin * (1.0 + np.abs(xh).max(axis=1) / np.where(positive, beta.min(axis=1), 1.0))
                r = np.where(checked, r, np.inf)
                near = np.clip(np.where(pos, (xh - x) / safe_eps, 0.0), lo, hi)  # the box point nearest x^
                anchor, anchor_ok = repair(near, x, spec)
                ok = anchor_ok & (~checked | positive) & ((((x + eps * anchor - xh) * w) ** 2).sum(axis=1) <= r**2)
        out = np.zeros_like(x)
        if not ok.any():
            return out
        x, xh, lo, hi, anchor, u = x[ok], xh[ok], lo[ok], hi[ok], anchor[ok], u[ok]
        if norm == "linf":
            project = clip_box(lo, hi)
            centers, radii = xh, b_eff[ok]
        else:
            project = clip_then_retract(lo, hi, anchor, x, xh, eps, w[ok], r[ok])
            centers = radii = None
        res = projected_ascent(
            self._objective(), x, random_start(u, lo, hi), project, self.steps, self.step_size, fgsm_origin="start",
            row_ids=row_ids[ok],
        )
        a, good = repair(res.a, x, spec, anchor=anchor, centers=centers, radii=radii)
        out[np.nonzero(ok)[0][good]] = a[good]
        return out


def clip_box(lo: np.ndarray, hi: np.ndarray):
    """The projection onto the box [lo, hi] (a-units)."""
    return lambda a: np.clip(a, lo, hi)


def clip_then_retract(lo, hi, anchor, x, xh, eps, w, r):
    """Clip to the box, then pull each row toward ``anchor`` (feasible) until ``||(x~ - x^) w||_2 <= r``.

    The set is convex and contains ``anchor``, so the feasible part of the segment is ``[0, t*]`` with
    ``t*`` solving ``||d0 + t v||^2 = r^2``. Rows with ``r = inf`` (unchecked) are only clipped.
    """

    def f(a: np.ndarray) -> np.ndarray:
        a = np.clip(a, lo, hi)
        d0 = (x + eps * anchor - xh) * w
        v = eps * (a - anchor) * w
        aa, bb, cc = (v * v).sum(1), (d0 * v).sum(1), (d0 * d0).sum(1) - r**2
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            t = (-bb + np.sqrt(np.maximum(bb * bb - aa * cc, 0.0))) / aa
        inside = (((x + eps * a - xh) * w) ** 2).sum(1) <= r**2
        t = np.where(inside | ~(aa > 0), 1.0, np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0))
        return anchor + t[:, None] * (a - anchor)

    return f
