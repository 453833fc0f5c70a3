"""Strategically-timed attack (Lin et al. 2017, Sec. 3.1) for continuous control.

Lin et al. attack an Atari agent only at steps where its action preference ``c(s)`` is large. With a
deterministic continuous-control victim there is no action distribution, so ``c(s)`` is the damage the
inner attack would do at ``s``:

==================  =============================  ==========================================================
criterion           inner objective                ``c(s)``
==================  =============================  ==========================================================
``value_drop``      ``critic``                     ``Q(s, pi(s)) - Q(s, pi(s + delta))``
``action``          ``action``                     ``||(pi(s + delta) - pi(s)) / s_a||`` (``s_a`` = action
                                                   half-range, as in the action objective)
==================  =============================  ==========================================================

with ``delta`` the inner attack's perturbation (``inner="fgsm"``, the default, gives Lin et al.'s one-step
``delta_fgsm``; ``inner="pgd"`` a stronger one). The attack fires where ``c(s) >= threshold`` and the
schedule allows it; elsewhere it outputs 0.

The threshold is the ``1 - target_rate`` quantile of ``c`` over states of clean runs
(:meth:`TimedAttack.calibrate`; :func:`collect_clean_states` gathers them from clean episodes of the arena's
batched engine), so on the clean-state distribution the attack fires on about ``target_rate`` of the
steps. It is meant for the arena's ``budget`` schedule (the attacker chooses *when* to spend rho*T attacks);
under attack the state distribution shifts (attacked states score differently), so a fixed threshold
misses the target rate. With ``adapt=True`` (the default) each env row therefore tracks its own threshold
online, starting from the calibrated one, by the Robbins-Monro quantile update
``theta <- theta + lr * (fired - target_rate)`` on every allowed step (``lr`` a fraction ``adapt_lr`` of the
spread of ``c`` over the calibration states), which converges to the ``1 - target_rate`` quantile of ``c``
under the states the attack itself produces. The realised rate (:attr:`TimedAttack.realised_rate`,
:meth:`TimedAttack.stats`) is reported, not assumed.

Randomness: as the inner attack (one ``uniform(-1, 1, N)`` draw per row per step); calibration uses one
generator seeded by its ``seed`` argument (its states are not env rows).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.attacks.common import (
    AscentResult,
    GradientAttack,
    ball_box,
    check_victim,
    finalize,
    split_attacker_obs,
)
from osrl_arena.attacks.fgsm import FGSM
from osrl_arena.attacks.pgd import PGD
from osrl_arena.errors import ConfigError

CRITERIA = {"value_drop": "critic", "action": "action"}
INNER = ("fgsm", "pgd")


class TimedAttack(BaseAgent):
    """Attack only the states where the inner attack's damage ``c(s)`` is in the top ``target_rate``.

    Args:
        victim: the victim (``actor``; ``critic`` for ``value_drop``).
        criterion: ``value_drop`` or ``action`` (table in the module docstring).
        target_rate: fraction of clean states to attack; None means the arena's ``spec.attack_rate``.
        inner: ``fgsm`` or ``pgd``; ``steps``/``step_size`` configure PGD.
        threshold: set the threshold directly instead of calling :meth:`calibrate`.
    """

    role = "attacker"

    def __init__(
        self,
        victim: Any,
        criterion: str = "value_drop",
        target_rate: float | None = None,
        inner: str = "fgsm",
        steps: int = 10,
        step_size: float | None = None,
        threshold: float | None = None,
        adapt: bool = True,
        adapt_lr: float = 0.1,
    ) -> None:
        super().__init__()
        if not adapt_lr > 0:
            raise ConfigError(f"adapt_lr must be > 0, got {adapt_lr!r}")
        self.adapt, self.adapt_lr = bool(adapt), float(adapt_lr)
        self._spread = 1.0  # scale of c for the online update; set by calibrate()
        self._row_threshold: np.ndarray | None = None
        if criterion not in CRITERIA:
            raise ConfigError(f"criterion must be one of {', '.join(map(repr, CRITERIA))}, got {criterion!r}")
        if inner not in INNER:
            raise ConfigError(f"inner must be one of {', '.join(map(repr, INNER))}, got {inner!r}")
        _check_rate(target_rate)
        objective = CRITERIA[criterion]
        check_victim(victim, objective)
        self.victim = victim
        self.criterion = criterion
        self.target_rate = target_rate
        self.inner: GradientAttack = (
            FGSM(victim, objective) if inner == "fgsm" else PGD(victim, objective, steps=steps, step_size=step_size)
        )
        self.threshold = None if threshold is None else float(threshold)
        self.name = "timed-value" if criterion == "value_drop" else "timed-action"
        self.reset_stats()

    # ---------------------------------------------------------------------------------- interface

    @property
    def reads_attack_rate(self) -> bool:
        """Whether its target rate is the arena's ``spec.attack_rate`` (no ``target_rate`` given): then it must
        not play arenas of several rates in one batch (:func:`osrl_arena.env.batch.play_batch` refuses)."""
        return self.target_rate is None

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        self.inner.setup(spec)

    def reset(self, seeds: Any) -> None:
        super().reset(seeds)
        self._row_threshold = None  # every row starts again from the calibrated threshold

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        super().reset_rows(rows, seeds)
        if self._row_threshold is not None:
            self._row_threshold[np.asarray(rows, dtype=np.int64)] = float(self.threshold)  # type: ignore[arg-type]

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        if self.threshold is None:
            raise RuntimeError(
                f"{self.name} has no threshold: call calibrate(states) with states of clean runs "
                "(see collect_clean_states) or pass threshold=... to the constructor"
            )
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        u = self._uniform((spec.obs_dim,), x.shape[0])
        a = np.zeros_like(x)
        rows = allowed & np.isfinite(x).all(axis=1)
        fire = np.zeros(x.shape[0], dtype=bool)
        if self._row_threshold is None or len(self._row_threshold) != x.shape[0]:
            self._row_threshold = np.full(x.shape[0], float(self.threshold))
        if rows.any():
            idx = np.nonzero(rows)[0]
            c, a_rows = self._criterion(x[rows], u[rows], row_ids=idx)
            hit = c >= (self._row_threshold[idx] if self.adapt else self.threshold)
            a[idx[hit]] = a_rows[hit]
            fire[idx[hit]] = True
            if self.adapt:
                rate = self._rate(None)
                self._row_threshold[idx] += self.adapt_lr * self._spread * (hit.astype(np.float64) - rate)
        self._steps += x.shape[0]
        self._allowed += int(allowed.sum())
        self._attacked += int(fire.sum())
        return finalize(a, x, spec)

    # ------------------------------------------------------------------------------- calibration

    def criterion_values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``c(s)`` (R,) for true states ``x`` (R, N) given the rows' uniform draws ``u`` (R, N)."""
        return self._criterion(np.asarray(x, dtype=np.float64), u)[0]

    def calibrate(
        self, states: np.ndarray, target_rate: float | None = None, seed: int = 0, chunk: int = 4096
    ) -> float:
        """Set and return the threshold: the ``1 - target_rate`` quantile of ``c`` over ``states`` (K, N).

        Also resets :meth:`stats`. Non-finite ``c`` (overflowing states) are left out of the quantile.
        """
        spec = self._spec()
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != spec.obs_dim or len(states) == 0:
            raise ConfigError(
                f"calibrate expected clean states of shape (K, {spec.obs_dim}) with K >= 1, got {states.shape}; "
                "collect them with collect_clean_states(victim, task, n_states)"
            )
        rate = self._rate(target_rate)
        rng = np.random.default_rng(seed)
        c = np.concatenate(
            [
                self.criterion_values(states[i : i + chunk], rng.uniform(-1.0, 1.0, size=states[i : i + chunk].shape))
                for i in range(0, len(states), chunk)
            ]
        )
        c = c[np.isfinite(c)]
        if len(c) == 0:
            raise ConfigError("calibrate: c(s) is not finite on any state; are the states from this task?")
        self.threshold = float(np.quantile(c, 1.0 - rate))
        lo_q, hi_q = np.quantile(c, [0.1, 0.9])
        self._spread = float(hi_q - lo_q) if hi_q > lo_q else max(abs(self.threshold), 1e-6)
        self.calibrated_rate = rate
        self.reset_stats()
        return self.threshold

    # -------------------------------------------------------------------------------------- stats

    def reset_stats(self) -> None:
        self._steps = self._allowed = self._attacked = 0

    @property
    def realised_rate(self) -> float:
        """Attacked row-steps / row-steps seen since the last calibrate() or reset_stats() (nan if none)."""
        return self._attacked / self._steps if self._steps else float("nan")

    def stats(self) -> dict[str, float]:
        """``steps`` seen, ``allowed`` by the schedule, ``attacked``, ``realised_rate``, ``threshold``."""
        return {
            "steps": self._steps,
            "allowed": self._allowed,
            "attacked": self._attacked,
            "realised_rate": self.realised_rate,
            "threshold": float("nan") if self.threshold is None else self.threshold,
        }

    # ------------------------------------------------------------------------------------ private

    def _rate(self, target_rate: float | None) -> float:
        rate = target_rate if target_rate is not None else self.target_rate
        if rate is None:
            rate = self._spec().attack_rate
        _check_rate(rate)
        return float(rate)

    def _criterion(
        self, x: np.ndarray, u: np.ndarray, row_ids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = ball_box(x, self._spec())
        res: AscentResult = self.inner.attack_rows(x, lo, hi, u, values=True, row_ids=row_ids)
        if self.criterion == "value_drop":
            # Both inner attacks evaluate J at 0 for the critic objective. J = -Q, so
            # Q(s, pi(s)) - Q(s, pi(s~)) = J(a) - J(0).
            assert res.value_at_zero is not None
            with np.errstate(invalid="ignore"):  # -inf - -inf: an overflowing state, NaN -> -inf below
                c = res.value - res.value_at_zero
        else:
            c = np.sqrt(np.maximum(res.value, 0.0))
        return np.where(np.isnan(c), -np.inf, c), res.a


def _check_rate(rate: float | None) -> None:
    if rate is not None and not 0.0 < rate <= 1.0:
        raise ConfigError(f"target_rate must be in (0, 1], got {rate!r}")


def collect_clean_states(
    victim: Any, task: str, n_states: int, seed: int = 0, max_episode_steps: int | None = None
) -> np.ndarray:
    """``(n_states, N)`` true observations of clean arena episodes of ``victim`` on ``task`` (no attack, no
    shield): episodes seeded ``seed, seed + 1, ...``, played 16 at a time through the batched engine, their
    states in episode order."""
    from osrl_arena.agents import NoAttack, Passthrough
    from osrl_arena.env.arena import ArenaEnv
    from osrl_arena.env.batch import play_batch

    if n_states < 1:
        raise ConfigError(f"n_states must be >= 1, got {n_states}")
    arenas = [ArenaEnv(task=task, eps=0.0, max_episode_steps=max_episode_steps) for _ in range(16)]
    for env in arenas[1:]:
        env.spec = arenas[0].spec  # one spec object, so the agents are set up once
    try:
        states: list[np.ndarray] = []
        while sum(len(s) for s in states) < n_states:
            seeds = list(range(seed, seed + len(arenas)))
            records = play_batch(NoAttack(), Passthrough(), victim, seeds, arenas=arenas, record_trajectory=True)
            states += [np.asarray(r.trajectory["true_obs"], dtype=np.float64) for r in records]  # type: ignore[index]
            seed += len(arenas)
        return np.concatenate(states)[:n_states]
    finally:
        for env in arenas:
            env.close()
