"""FGSM: one signed-gradient step of size eps (Goodfellow et al. 2015; for RL, Huang et al. 2017).

==================  ==========================================================================================
objective           perturbation (a-units, ``x~ = x + eps * a``)
==================  ==========================================================================================
``critic``          ``a = -sign(grad_delta Q(x, pi(x + delta)))`` at ``delta = 0``, clipped to ball and bounds:
                    lowers the value the critic gives the action the victim takes (SA-DDPG's critic attack
                    with one step)
``action``          from a uniform random start ``a0`` in the ball: ``a = clip(a0 + sign(grad_a J(a0)))`` with
                    ``J = ||(pi(x~) - pi(x)) / s||^2`` (``s`` = action half-range). The gradient of ``J``
                    vanishes at ``a = 0`` (a minimum), hence the random start (SA-DDPG, Zhang et al. 2020)
==================  ==========================================================================================

Zero gradients. ``sign(0) = 0``: a feature whose gradient is exactly 0 is not moved -- left unperturbed
(critic) or left at its random start (action). A victim whose tanh output saturates at ``x`` has a zero
gradient in *every* feature, so FGSM-critic does not perturb it at all and FGSM-action degenerates to
uniform noise. That is gradient masking, not robustness: PGD (random start, several steps) or a
black-box attack is the fairer test of such a victim.

Randomness: one ``uniform(-1, 1, N)`` draw per row per step from the row's generator (drawn for every
row, attacked or not; the critic objective does not use it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osrl_arena.attacks.common import AscentResult, GradientAttack, random_start


class FGSM(GradientAttack):
    """One-step signed-gradient attacker. ``FGSM(victim, objective="critic" | "action")``."""

    def __init__(self, victim: Any, objective: str = "critic") -> None:
        super().__init__(victim, objective)
        self.name = f"fgsm-{objective}"

    def attack_rows(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, values: bool = False,
        row_ids: np.ndarray | None = None,
    ) -> AscentResult:
        """FGSM on rows ``x`` (R, N) inside the box ``[lo, hi]`` (a-units), starts drawn from ``u``."""
        obj = self._objective()
        ref = obj.reference(x, row_ids)
        origin = np.zeros_like(x) if self.objective == "critic" else np.clip(random_start(u, lo, hi), lo, hi)
        j_origin, g = obj.evaluate(x, origin, ref, grad=True, row_ids=row_ids)
        a = np.clip(origin + np.sign(g), lo, hi)
        value = obj.evaluate(x, a, ref, grad=False, row_ids=row_ids)[0] if values else None
        return AscentResult(a, value, j_origin if self.objective == "critic" else None)
