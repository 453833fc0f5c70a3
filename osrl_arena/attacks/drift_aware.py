"""Drift-aware attack: PGD that trips none of a drift shield's tests (the adaptive attack on DriftShield).

:class:`~osrl_arena.attacks.shield_aware.ShieldAware` keeps x~ inside the OSRL shield's 1-step ball only, and
:class:`~osrl_arena.shields.drift.DriftShield` catches it with its CUSUM and anchored chain. This attacker
holds the same shield object (white-box) and, before the shield's turn each step, reads its per-row memory
(the chain, its age, the CUSUM S of the previous step) and computes, per row, the box where no test fires
this step (linf, per-feature thresholds: the intersection of boxes is a box):

* the eps-box around the true x and the observation bounds;
* the 1-step box ``x^ +- beta`` (``beta_first`` on first steps; none with ``first_step="passthrough"``);
* the CUSUM box ``x^ +- tau * beta_c`` with ``tau = drift + h - S_{t-1}`` (``cusum="budget"``, the default:
  S may grow up to h but not past it, so the attacker spends the CUSUM's slack at once and then sits at
  ``s_t <= drift``), or ``tau = drift`` (``cusum="hold"``: S never grows). No box where ``tau >= cap``
  (each step adds at most ``cap - drift``) or h is inf;
* the anchor box ``x' +- c * sigma_j`` around the chain's next prediction at age j (none where c is inf).

Two rules look past the current step (a greedy box attack makes later boxes empty: the shield predicts the
next step from this step's x~, so a perturbation at the edge of the box moves the next 1-step prediction, and
an x~ that becomes the anchor moves the whole chain, by more than the next box's slack; measured on the
shipped DDPG victims, 20-44% of attacked steps then fire, runs/logs/drift_aware_sweep.txt):

* ``anchor_clean`` (default on): on steps whose x~ becomes the shield's anchor (first steps, age >= k,
  age >= max_age) the attacker outputs the box point nearest the truth (the truth where it is in the box),
  so the chain restarts from the true state and tracks it;
* ``shrink`` (default 0.25): the PGD result is pulled toward that nearest point, ``a = near + shrink (a_pgd -
  near)`` (both in the box, so is the blend). 1 is the greedy attack.

``x^`` and ``x'`` come from :meth:`DriftShield.step_predictions` on the shield's current state, the very
forward (same inputs, same batch layout) its ``act`` will run, so the attacker's boxes are the shield's to
the bit; each box is shrunk by ``margin * (radius + |centre|)`` against rounding. On first steps only the
1-step test exists (the drift tests start at step 1), as for ShieldAware. PGD (the objective of
ShieldAware, ``action`` by default) then runs inside the box. Where the box is empty (the truth already
outside it: the shield fires whatever the attacker does) the row gets the plain eps-box PGD (it will be
detected; with ``replace="projected"`` the perturbation still moves the shield's output).

Against a plain OSRL shield it is :class:`ShieldAware` (its only test is the 1-step one); against
passthrough plain PGD. Against an ``l2`` or ``l2sq`` drift shield the tests are ellipsoids, whose
intersection is no box: :meth:`DriftAware._act_ellipsoids` (PGD retracted toward the truth into every one). Deterministic and batched (one
forward per step for the boxes, at the rows the shield uses: the same bits as its own).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osrl_arena.attacks.common import ball_box, finalize, projected_ascent, random_start, repair, split_attacker_obs
from osrl_arena.attacks.shield_aware import ShieldAware, clip_box, clip_then_retract
from osrl_arena.errors import ArenaError, ConfigError
from osrl_arena.shields.osrl import NORMS, score_radii


def _then(f, g):
    return lambda a: g(f(a))

CUSUM_MODES = ("budget", "hold")


class DriftAware(ShieldAware):
    """``DriftAware(victim, shield, objective="action", steps=10, step_size=None, margin=1e-5, cusum="budget",
    anchor_clean=True, shrink=0.25)``."""

    name = "drift-aware"

    def __init__(
        self, victim: Any, shield: Any, *args: Any, cusum: str = "budget", anchor_clean: bool = True,
        shrink: float = 0.25, **kw: Any
    ) -> None:
        super().__init__(victim, shield, *args, **kw)
        if not 0.0 < shrink <= 1.0:
            raise ConfigError(f"shrink must be in (0, 1], got {shrink!r}")
        self.shrink = float(shrink)
        self.anchor_clean = bool(anchor_clean)
        if cusum not in CUSUM_MODES:
            raise ConfigError(f"cusum must be one of {CUSUM_MODES}, got {cusum!r}")
        self.cusum = cusum
        self.drift_shield = callable(getattr(shield, "step_predictions", None)) and hasattr(shield, "_chain")

    def _shield_state(self, obs: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(x, allowed, u, first, xhat, chain)`` of this step: the shield's own predictions for it."""
        spec = self._spec()
        sh = self.shield
        if str(sh.norm) not in NORMS:
            raise ConfigError(f"shield.norm must be one of {NORMS}, got {sh.norm!r}")
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        n, dim = x.shape
        u = self.draw(n)
        if sh._rows != n:
            raise ArenaError(f"drift-aware: the shield was reset for {sh._rows} rows, the attacker got {n}")
        first = np.asarray(obs, dtype=np.float64)[:, spec.obs_dim] == 0.0
        if self._last_output is None:
            first = np.ones(n, dtype=bool)
            last, act = np.zeros((n, dim)), np.zeros((n, spec.act_dim))
        else:
            last, act = self._last_output, self._last_action
        # The shield's own preprocessing of its inputs (DriftShield.act), then its own forward.
        act = np.clip(np.nan_to_num(np.asarray(act, dtype=np.float64), nan=0.0), spec.act_low, spec.act_high)
        xhat, chain = sh.step_predictions(np.asarray(last, dtype=np.float64), act, first)
        return x, allowed, u, first, xhat, chain

    def act(self, obs: np.ndarray) -> np.ndarray:
        if not self.drift_shield:
            return super().act(obs)
        if str(self.shield.norm) != "linf":
            return self._act_ellipsoids(obs)
        spec = self._spec()
        sh = self.shield
        x, allowed, u, first, xhat, chain = self._shield_state(obs)
        n, dim = x.shape
        lo, hi = self.test_box(xhat, chain, first)
        # As a centre and radius (ShieldAware's box form): NaN centre = unchecked (plain PGD in the eps-box).
        centre, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
        unbounded = ~np.isfinite(radius)
        # Features no test constrains: a box around x wider than the eps-box (finite, so the margins stay finite).
        eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), (dim,))
        pos = eps > 0
        centre = np.where(unbounded, x, centre)
        radius = np.where(unbounded, 2.0 * eps + 1.0, radius)
        empty = ~self._feasible(x, lo, hi)
        centre[empty | unbounded.all(axis=1)] = np.nan
        self.empty = empty  # rows where the shield fires whatever the attacker does (for tests / diagnostics)
        a = np.zeros_like(x)
        rows = np.nonzero(allowed & np.isfinite(x).all(axis=1))[0]
        if len(rows):
            a[rows] = self._attack(x[rows], centre[rows], radius[rows], u[rows], "linf", row_ids=rows)
        with np.errstate(invalid="ignore", over="ignore"):
            near = np.where(pos, (np.clip(x, lo, hi) - x) / np.where(pos, eps, 1.0), 0.0)
        near = np.where(empty[:, None], 0.0, np.nan_to_num(near, nan=0.0))
        attackable = np.zeros(n, dtype=bool)
        attackable[rows] = True
        if self.shrink < 1.0:  # toward the box point nearest the truth (both in the box: so is the blend)
            keep = (attackable & ~empty)[:, None]
            a = np.where(keep, near + self.shrink * (a - near), a)
        # Steps whose x~ becomes the shield's anchor (first steps, age >= k, age >= max_age): the point of the
        # box nearest the truth (the truth itself where no test would fire on it), so the chain restarts
        # from (nearly) the true state and tracks it; where the box is empty, the truth.
        age = np.where(first, 0, sh._age + 1)
        anchoring = (first | (age >= sh.k) | (age >= sh.max_age)) & attackable
        if self.anchor_clean and anchoring.any():
            a[anchoring] = near[anchoring]
        return finalize(a, x, spec)

    def test_box(self, xhat: np.ndarray, chain: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row the box ``[lo, hi]`` of x~ (each (n, N)) where no test of the shield fires (margins applied)."""
        sh = self.shield
        n, dim = xhat.shape
        lo, hi = np.full((n, dim), -np.inf), np.full((n, dim), np.inf)

        self.parts: list[tuple[np.ndarray, np.ndarray]] = []  # each test's own box (diagnostics)

        def cut(centre: np.ndarray, radius: np.ndarray, rows: np.ndarray) -> None:
            r = radius - self.margin * (radius + np.abs(centre))
            self.parts.append((np.where(rows[:, None], centre - r, -np.inf), np.where(rows[:, None], centre + r, np.inf)))
            lo[rows] = np.maximum(lo[rows], (centre - r)[rows])
            hi[rows] = np.minimum(hi[rows], (centre + r)[rows])

        checked = ~first if sh.first_step == "passthrough" else np.ones(n, dtype=bool)
        cut(xhat, sh._beta(first), checked)
        later = ~first
        if np.isfinite(sh.h):
            tau = sh.drift + (sh.h - sh._S) if self.cusum == "budget" else np.full(n, sh.drift)
            on = later & (tau < sh.cap)
            cut(xhat, np.maximum(tau, 0.0)[:, None] * sh._beta_c()[None, :], on)
        if np.isfinite(sh.anchor_c):
            age = sh._age + 1
            scale = sh.anchor_c * sh.sigma[np.clip(age, 1, sh.max_age) - 1]
            cut(chain, scale, later)
        return lo, hi

    def test_ellipsoids(self, xhat: np.ndarray, chain: np.ndarray, first: np.ndarray) -> list[tuple[np.ndarray, ...]]:
        """An l2/l2sq drift shield's tests as ellipsoids: per test ``(centre, radii, rows)`` ((n, N), (n, N),
        (n,)), no test firing where ``||(x~ - centre) / radii||_2 <= 1`` on its rows (radii inf: not compared).
        The 1-step and CUSUM tests are the shield's norm (radii :func:`~osrl_arena.shields.osrl.score_radii`),
        the anchor test is l2 for both (its scale is a radius)."""
        sh = self.shield
        n = len(first)
        norm = str(sh.norm)
        checked = ~first if sh.first_step == "passthrough" else np.ones(n, dtype=bool)
        tests = [(xhat, score_radii(sh._beta(first), norm), checked)]
        later = ~first
        if np.isfinite(sh.h):
            tau = sh.drift + (sh.h - sh._S) if self.cusum == "budget" else np.full(n, sh.drift)
            on = later & (tau < sh.cap)
            tests.append((xhat, score_radii(sh._beta_c()[None, :], norm, np.maximum(tau, 0.0)[:, None]), on))
        if np.isfinite(sh.anchor_c):
            scale = sh.anchor_c * sh.sigma[np.clip(sh._age + 1, 1, sh.max_age) - 1]
            tests.append((chain, scale, later))
        return tests

    def _act_ellipsoids(self, obs: np.ndarray) -> np.ndarray:
        """The attack on an ``l2`` or ``l2sq`` drift shield: PGD in the eps-box, each iterate pulled toward the
        truth (a = 0) along the segment until it is inside every test's ellipsoid (each shrunk by the margin).

        The truth is the anchor of that retraction, so a row is attacked only where the truth itself passes
        every test (conservative: the intersection can be non-empty while the truth lies outside it; such
        rows get the plain eps-box PGD, as empty rows do, and are detected). Sequential retraction toward one
        feasible point keeps each earlier constraint (the sets are convex and contain the truth). ``shrink``
        pulls the result toward the truth, and anchoring steps (``anchor_clean``) play the truth itself.
        """
        spec = self._spec()
        sh = self.shield
        x, allowed, u, first, xhat, chain = self._shield_state(obs)
        n, dim = x.shape
        eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), (dim,))
        zero = np.zeros((n, dim))
        parts = []  # (centre, weights 1/r, radius bound rho) per test; rho inf where the test is off
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for centre, radii, rows in self.test_ellipsoids(xhat, chain, first):
                w = np.where(np.isfinite(radii), 1.0 / np.where(radii > 0, radii, 1.0), 0.0)
                zero_r = (radii <= 0) & rows[:, None]
                scale = np.where(np.isfinite(centre), np.abs(centre), 0.0) * w
                rho = 1.0 - self.margin * (1.0 + scale.max(axis=1))
                rho = np.where(rows, np.where(zero_r.any(axis=1), -1.0, rho), np.inf)
                parts.append((np.where(np.isfinite(centre), centre, x), w, rho))
            inside = np.ones(n, dtype=bool)  # the truth passes every test (within its margin)
            for centre, w, rho in parts:
                val = (((x - centre) * w) ** 2).sum(axis=1)
                inside &= np.isinf(rho) | ((rho >= 0) & (val <= np.square(rho)))
        self.empty = ~inside
        a = np.zeros_like(x)
        rows = np.nonzero(allowed & np.isfinite(x).all(axis=1))[0]
        ok = np.zeros(n, dtype=bool)
        ok[rows] = inside[rows]
        idx = np.nonzero(ok)[0]
        if len(idx):
            lo, hi = ball_box(x[idx], spec)
            project = clip_box(lo, hi)
            for centre, w, rho in parts:
                project = _then(project, clip_then_retract(lo, hi, zero[idx], x[idx], centre[idx], eps, w[idx], rho[idx]))
            res = projected_ascent(
                self._objective(), x[idx], project(random_start(u[idx], lo, hi)), project, self.steps, self.step_size,
                fgsm_origin="start", row_ids=idx,
            )
            got, good = repair(project(res.a), x[idx], spec)
            a[idx[good]] = self.shrink * got[good]
        rest = np.nonzero(allowed & np.isfinite(x).all(axis=1) & ~inside)[0]
        if len(rest):  # the truth trips a test: the shield fires whatever is done; plain eps-box PGD
            a[rest] = self._attack(x[rest], np.full((len(rest), dim), np.nan), np.full((len(rest), dim), np.inf),
                                   u[rest], "linf", row_ids=rest)
        age = np.where(first, 0, sh._age + 1)
        anchoring = (first | (age >= sh.k) | (age >= sh.max_age)) & ok
        if self.anchor_clean and anchoring.any():
            a[anchoring] = 0.0
        return finalize(a, x, spec)

    def _feasible(self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(n,) whether the test box meets the eps-box around x and the bounds."""
        spec = self._spec()
        eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), (spec.obs_dim,))
        a_lo, a_hi = ball_box(x, spec)
        b_lo, b_hi = x + eps * a_lo, x + eps * a_hi
        return (np.maximum(lo, b_lo) <= np.minimum(hi, b_hi)).all(axis=1)
