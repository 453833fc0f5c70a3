"""Shield-aware attack on a learned shield: PGD through the shield's own policy (an adaptive, white-box attack).

A learned shield (:class:`osrl_arena.shields.learned.LearnedShield`) has no detector to stay under: it maps
what it receives, ``x~_t``, and what it has seen (its last ``history`` shield observations, its last output,
the victim's last action) to ``clip(x~ + eps * S(.), low, high)``, and the victim acts on that. Its network
is differentiable, so the attacker that knows it optimises through it: PGD on

    J(a) = || (pi(shield(x + eps * a)) - pi(x)) / s ||^2

(``objective="action"``, :class:`~osrl_arena.attacks.common.Objective`; ``critic``:
``-Q(x, pi(shield(x~)))``), with everything the shield will see this step fixed but ``x~``. That context is
what the arena shows the shield, rebuilt by the attacker from the infos it observes after each victim turn
(``perturbed_obs``, ``shielded_obs``, ``victim_action``) and stacked as the shield stacks it, so it is the
shield's exact input. ``make_attacker("shield-aware", victim, shield=learned)`` (and ``drift-aware``) makes
this attack; against an OSRL shield the same names stay inside its tests
(:func:`~osrl_arena.attacks.shield_aware.make_shield_aware`).

Cost: PGD's ``steps + 1`` batched forward/backward passes, each through the shield's network and the
victim's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from osrl_arena.agents import ArenaSpec
from osrl_arena.attacks.common import Objective
from osrl_arena.attacks.pgd import PGD
from osrl_arena.env.role import History
from osrl_arena.errors import ArenaError
from osrl_arena.rows import blocked


class ShieldedObjective(Objective):
    """An :class:`Objective` whose victim acts on a learned shield's output; :attr:`context` (n, k * D) is the
    shield's input of this step for every row of the batch (rows evaluated are picked by their ``row_ids``),
    with the slot of ``x~`` to be filled in."""

    def __init__(self, victim: Any, kind: str, spec: ArenaSpec, *, shield: Any, **kw: Any) -> None:
        super().__init__(victim, kind, spec, **kw)
        self.shield_actor = shield.policy.actor
        n, d = spec.obs_dim, spec.shield_obs_dim
        self._slot = slice((shield.history - 1) * d, (shield.history - 1) * d + n)
        as32 = lambda v: torch.as_tensor(np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy(),  # noqa: E731
                                         dtype=torch.float32, device=self.device)
        self._eps, self._low, self._high = as32(spec.eps), as32(spec.low), as32(spec.high)
        self.context: torch.Tensor | None = None

    def perceived(self, xt: torch.Tensor, row_ids: np.ndarray | None) -> torch.Tensor:
        rows = np.arange(xt.shape[0]) if row_ids is None else row_ids
        if self.context is None or self.context.shape[0] <= int(np.max(rows, initial=-1)):
            raise RuntimeError("ShieldedObjective.context must hold the shield's input of every row of the batch")
        ctx, s = self.context[torch.as_tensor(rows, dtype=torch.long)], self._slot
        inp = torch.cat([ctx[:, : s.start], xt, ctx[:, s.stop :]], dim=1)
        a = torch.clamp(blocked(self.shield_actor, inp, row_ids=row_ids), -1.0, 1.0)
        return torch.minimum(torch.maximum(xt + self._eps * a, self._low), self._high)


class ThroughShield(PGD):
    """``ThroughShield(victim, shield, objective="action", steps=10, step_size=None)``; see the module docstring."""

    name = "shield-aware"
    objective_class = ShieldedObjective

    def __init__(self, victim: Any, shield: Any, objective: str = "action", steps: int = 10,
                 step_size: float | None = None) -> None:
        super().__init__(victim, objective, steps=steps, step_size=step_size)
        self.name = "shield-aware"
        self.shield = shield
        self._frames = History(shield.history)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._context = np.zeros((0, 0))

    def objective_options(self) -> dict[str, Any]:
        return {"shield": self.shield}

    def reset(self, seeds: Any) -> None:
        super().reset(seeds)
        self._frames.reset()
        self._last = None

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        super().reset_rows(rows, seeds)
        self._frames.reset_rows(rows)
        if self._last is not None:
            for part in self._last:
                part[np.asarray(rows, dtype=np.int64)] = 0.0

    def _shield_obs(self, xt: np.ndarray, first: np.ndarray) -> np.ndarray:
        """The shield observations ``[x~, last output, victim's last action, first]`` (n, D) of this step."""
        spec = self._spec()
        n = xt.shape[0]
        out, act = self._last if self._last is not None else (np.zeros((n, spec.obs_dim)), np.zeros((n, spec.act_dim)))
        return np.column_stack([xt, np.where(first[:, None], 0.0, out), np.where(first[:, None], 0.0, act),
                                first.astype(np.float64)])

    def observe(self, info: dict[str, Any]) -> None:
        """Push this step's shield observation, as the shield stacked it, and keep its output and the action."""
        spec = self._spec()
        try:
            xt = np.array(info["perturbed_obs"], dtype=np.float64, ndmin=2)
            out = np.array(info["shielded_obs"], dtype=np.float64, ndmin=2)
            act = np.array(info["victim_action"], dtype=np.float64, ndmin=2)
            step = np.array(info["step"], ndmin=1)
        except KeyError as err:
            raise ArenaError(
                f"ThroughShield.observe needs info[{err.args[0]!r}]: the arena passes 'perturbed_obs', 'shielded_obs', "
                "'victim_action' and 'step' after the victim's turn"
            ) from err
        if xt.shape != (len(self.rngs), spec.obs_dim):
            raise ArenaError(f"ThroughShield.observe expected perturbed_obs ({len(self.rngs)}, {spec.obs_dim}), got {xt.shape}")
        self._frames.push(self._shield_obs(xt, step.reshape(-1) == 0))
        self._last = (out, act)

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        obs = np.asarray(obs, dtype=np.float64)
        n, d = obs.shape[0], spec.shield_obs_dim
        first = obs[:, spec.obs_dim] == 0.0  # t/T == 0
        now = self._shield_obs(np.zeros((n, spec.obs_dim)), first)  # x~ is the variable
        self._context = np.concatenate([self._frames.previous(n, d), now], axis=1)
        obj = self._objective()
        obj.context = torch.as_tensor(self._context, dtype=torch.float32, device=obj.device)
        try:
            return super().act(obs)
        finally:
            obj.context = None
