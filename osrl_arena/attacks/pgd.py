"""PGD: projected signed-gradient ascent with a random start (Madry et al. 2018; SA-DDPG's attack).

``PGD(victim, objective, steps=10, step_size=None)`` maximises the same objectives as
:mod:`osrl_arena.attacks.fgsm` over the eps-ball intersected with the observation bounds:

* start: ``a0`` uniform in the ball-and-bounds box (one ``uniform(-1, 1, N)`` draw per row per step);
* ``steps`` times: ``a <- project(a + step_size * sign(grad_a J(a)))``, ``project`` = clip to the box;
* step size ``eps / steps`` by default (``step_size`` is in units of eps): SA-DDPG's evaluation code sets the
  attack step ``alpha = eps / iteration`` when ``alpha`` is ``"auto"`` (``eval_ddpg.py``), not Madry's
  ``2.5 * eps / steps``;
* the result is the best point evaluated by the objective, among the start, every iterate, and the FGSM
  point from the same origin (0 for ``critic``, the random start for ``action``; plus 0 itself for
  ``critic``), so PGD's objective is never below FGSM's on the same states and seeds.

Cost: ``steps + 1`` batched forward/backward passes (``steps + 2`` for ``critic``), none per row.
Zero gradients: see :mod:`osrl_arena.attacks.fgsm`; PGD's random start still perturbs a saturated victim.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osrl_arena.attacks.common import AscentResult, GradientAttack, projected_ascent, random_start
from osrl_arena.errors import ConfigError


class PGD(GradientAttack):
    """Multi-step attacker; see the module docstring."""

    def __init__(self, victim: Any, objective: str = "critic", steps: int = 10, step_size: float | None = None) -> None:
        super().__init__(victim, objective)
        if int(steps) != steps or steps < 1:
            raise ConfigError(f"steps must be an integer >= 1, got {steps!r}")
        if step_size is not None and not step_size > 0:
            raise ConfigError(f"step_size must be > 0 (in units of eps), got {step_size!r}; None means eps / steps")
        self.steps = int(steps)
        self.step_size = 1.0 / self.steps if step_size is None else float(step_size)
        self.name = f"pgd-{objective}"

    def attack_rows(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, values: bool = False,
        row_ids: np.ndarray | None = None, ref: Any = None,
    ) -> AscentResult:
        """PGD on rows ``x`` (R, N) inside the box ``[lo, hi]`` (a-units), starts drawn from ``u``; ``ref``: the
        objective's per-row constant, if not its own :meth:`~osrl_arena.attacks.common.Objective.reference`."""
        zero_ok = ((lo <= 0) & (hi >= 0)).all(axis=1)
        return projected_ascent(
            self._objective(),
            x,
            random_start(u, lo, hi),
            lambda a: np.clip(a, lo, hi),
            self.steps,
            self.step_size,
            fgsm_origin="zero" if self.objective == "critic" else "start",
            zero_ok=zero_ok,
            row_ids=row_ids,
            ref=ref,
        )
