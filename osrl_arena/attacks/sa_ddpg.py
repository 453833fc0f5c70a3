"""SA_DDPG's attacks by their definitions (Zhang et al., NeurIPS 2020, Section 6 and its ``robust_ddpg.py``).

All are L-inf in the arena's eps (with ``eps_unit="scale"`` and SA_DDPG's ``state_std`` on the victim's card,
exactly SA_DDPG's normalised box). ``PGD`` here is SA_DDPG's, which differs from :mod:`osrl_arena.attacks.pgd`:

* start: ``x + u * eps / steps`` with ``u`` uniform in [-1, 1]^N (a small random start of one step's size,
  not a point anywhere in the ball);
* ``steps`` times (default 10): ``a <- clip(a + step * sign(dJ/da), ball)`` with ``step = eps / steps``;
* the result is the **last** iterate (not the best point seen).

=============  ==============================================================================================
name           objective ``J`` maximised (``x~`` the perturbed, ``x`` the true observation)
=============  ==============================================================================================
``sa-critic``  ``-Q(x, pi(x~))`` with the victim's own critic (SA_DDPG's "critic" attack)
``mad``        ``sum_j ((pi(x~) - pi(x)) / s)_j^2``, ``s`` the card's ``action_std`` (or the action half-range):
               maximal action difference (SA_DDPG's "action" attack)
``rs``         ``-Q_rs(x, pi(x~))`` with a robust-Sarsa Q of the victim's policy (robust Sarsa attack): by
               default the one on the victim's card (SA_DDPG's released ``_sarsa_`` critics), or ``critic=``
``rs-mad``     ``-(1 - r) Q_rs(x, pi(x~)) + r mean_j ((pi(x~) - pi(x)) / s)_j^2``, ``r`` the card's
               ``sarsa_action_ratio`` (SA_DDPG's per-task setting) or ``ratio=``
=============  ==============================================================================================

SA_DDPG's "random" attack (uniform in the normalised box) is the registered ``uniform`` attacker, and the OSRL
paper's one-step FGSM is ``fgsm-critic``. Cost: ``steps`` batched forward/backward passes per step of the
arena, none per row. Randomness: one ``uniform(-1, 1, N)`` draw per row per step, as the other attacks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osrl_arena.attacks.common import AscentResult, GradientAttack
from osrl_arena.errors import ConfigError

#: name -> (objective of :class:`~osrl_arena.attacks.common.Objective`, uses the robust-Sarsa critic)
VARIANTS = {
    "sa-critic": ("critic", False),
    "mad": ("action", False),
    "rs": ("critic", True),
    "rs-mad": ("critic+action", True),
}


class SAPGD(GradientAttack):
    """SA_DDPG's PGD attack; see the module docstring.

    Args:
        victim: a victim with ``actor`` (and ``critic`` for ``sa-critic``).
        variant: one of :data:`VARIANTS`.
        steps: iterations (SA_DDPG: 10); the step is ``eps / steps``.
        critic: for ``rs``/``rs-mad``: a robust Q ``(obs, act) -> (B, 1)`` of the victim's policy; default the
            robust-Sarsa critic named on the victim's card.
        ratio: for ``rs-mad``: the weight of the action term; default the card's ``attack.sarsa_action_ratio``.
        action_scale: per-dimension action scale of the action term; default the card's ``action_std``.
    """

    def __init__(
        self,
        victim: Any,
        variant: str = "sa-critic",
        steps: int = 10,
        critic: Any = None,
        ratio: float | None = None,
        action_scale: np.ndarray | None = None,
    ) -> None:
        if variant not in VARIANTS:
            raise ConfigError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        objective, robust = VARIANTS[variant]
        super().__init__(victim, "action" if robust else objective)
        self.objective = objective
        if int(steps) != steps or steps < 1:
            raise ConfigError(f"steps must be an integer >= 1, got {steps!r}")
        self.steps = int(steps)
        self.variant = variant
        self.name = variant
        card = getattr(victim, "card", {}) or {}
        if robust and critic is None:
            from osrl_arena.victims.deeprl import load_sarsa_critic

            critic = load_sarsa_critic(victim)
        self.critic = critic if robust else None
        if objective == "critic+action" and ratio is None:
            ratio = (card.get("attack") or {}).get("sarsa_action_ratio")
            if ratio is None:
                raise ConfigError(
                    f"attacker {variant!r}: the card of victim {getattr(victim, 'name', '?')} has no "
                    "attack.sarsa_action_ratio; pass ratio=..."
                )
        self.ratio = 0.5 if ratio is None else float(ratio)
        if action_scale is None and card.get("action_std"):
            action_scale = np.asarray(card["action_std"], dtype=np.float64)
        self.action_scale = action_scale

    def objective_options(self) -> dict[str, Any]:
        return {"critic": self.critic, "action_scale": self.action_scale, "ratio": self.ratio}

    def attack_rows(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, values: bool = False,
        row_ids: np.ndarray | None = None,
    ) -> AscentResult:
        """SA_DDPG's PGD on rows ``x`` (R, N) inside the box ``[lo, hi]`` (a-units), started from ``u``."""
        obj = self._objective()
        ref = obj.reference(x, row_ids)
        step = 1.0 / self.steps
        a = np.clip(u * step, lo, hi)
        for _ in range(self.steps):
            g = obj.evaluate(x, a, ref, grad=True, row_ids=row_ids)[1]
            a = np.clip(a + step * np.sign(g), lo, hi)
        value = obj.evaluate(x, a, ref, grad=False, row_ids=row_ids)[0] if values else None
        return AscentResult(a, value)
