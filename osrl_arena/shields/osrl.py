"""The OSRL shield: predict the observation, compare, replace when they disagree (paper Algorithm 2).

At step t the shield observes ``[x~_t, its last output, the victim's last action a_{t-1}, first step]``
(layout in :mod:`osrl_arena.agents`). It predicts x^_t = f(last output, a_{t-1}) with its dynamics model. The
last output is x~_{t-1} when it let that through and x^_{t-1} when it replaced it, so the shield needs no
memory of its own: under a sustained attack it rolls forward from its own predictions (Algorithm 2, line 7
with x_{t-1} the input the policy last acted on) and re-synchronises as soon as x~ falls back within beta.

Detection (Algorithm 2, line 8): with d = x~_t - x^_t and beta (a scalar or one value per feature),
fire iff the score of :func:`exceed_score` is > 1: ``linf`` ``max_i |d_i| / beta_i``, ``l2``
``||d / beta||_2``, ``l2sq`` ``sum_i d_i^2 / beta_i`` (Sec. 3.2's "squared L2": beta bounds a squared
distance). ``beta="eps/2"`` is half the eps in the arena's eps unit (:func:`eps_half`): with
``eps_unit="scale"`` the residual is compared in units of the victim's fixed scale, as the paper did with
SA_DDPG's ``state_std`` (``linf``: some ``|d_i| / scale_i > eps/2``; ``l2sq``: ``sum_i (d_i / scale_i)^2 >
eps/2`` over the features of nonzero scale). For a scalar beta ``linf``/``l2`` fire iff ``||d|| > beta``,
``l2sq`` iff ``||d||_2^2 > beta``; the undetected region is a box (``linf``) or an axis-aligned ellipsoid
with radii :func:`score_radii` (``l2``, ``l2sq``). When it fires the shield outputs x^_t, else x~_t; the
output is always clipped into the spec's [low, high] and is always finite.

First step (flag = 1): there is no previous step to predict from. With ``first_step="mean"`` (default)
x^_0 is the data's mean initial observation (the model's ``init_obs_mean``), so an attack on the very first
observation is caught too; MuJoCo's initial states are the same up to small noise, far inside eps/2 for
the paper's eps levels. First-step rows are compared with ``beta_first`` (default: beta), because that
guess errs by the initial-state noise, not by the model's 1-step error. ``first_step="passthrough"`` lets
x~_0 through unchecked.

Beyond the paper:

* ``replace="projected"``: on firing output the projection of x^_t onto the box [x~_t - eps, x~_t + eps].
  The truth always lies in that box (the threat model), so per feature the projection is never farther
  from the truth than x^_t; rolled forward, the prediction can drift at most eps from the truth.
* ``gate`` (ensembles): fire as usual, but where the members disagree by more than ``gate`` (delta-std
  units, see :meth:`EnsembleDynamics.disagreement`) the model is unsure: blend
  w x^ + (1 - w) x~ with w = gate / disagreement. ``gate="auto"`` uses the model's ``disagreement_ref``
  (99th percentile of its disagreement on validation data).
* ``detection="oracle"`` (a diagnostic, not a defence): fire exactly on the steps the attacker changed, as
  the arena's ``attacked`` flag says (the driver hands it over before each act: :meth:`observe_attacked`).
  Detection is then perfect, so the shield's return measures its prediction alone; with the ``sim`` model
  prediction is exact too, and the shield is the most any OSRL-style shield can do.
* ``beta="calibrated"``: beta = s * residual_std and beta_first = s * init_obs_std (per feature), with s
  found by bisection so that the closed-loop firing rate on clean episodes is ``target_fpr``
  (:func:`osrl_arena.shields.loop.calibrate_beta`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.dynamics.models import DynamicsModel
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.rows import blocked
from osrl_arena.shields.loop import calibrate_beta

NORMS = ("linf", "l2", "l2sq")
FIRST_STEP = ("mean", "passthrough")
REPLACE = ("prediction", "projected")
UNSURE = ("check", "pass")
DETECTION = ("rule", "oracle")


def score_radii(beta: np.ndarray | float, norm: str, level: float | np.ndarray = 1.0) -> np.ndarray:
    """Per-feature radii of the region ``{d : score(d) <= level}`` of :func:`exceed_score` (a box for
    ``linf``, an axis-aligned ellipsoid for ``l2`` and ``l2sq``): ``level * beta`` for ``linf`` and ``l2``,
    ``sqrt(level * beta)`` for ``l2sq`` (whose beta bounds a squared residual). ``level`` may be (B, 1)."""
    b = np.asarray(beta, dtype=np.float64) * level
    return np.sqrt(b) if norm == "l2sq" else b


def score_radii_inverse(radii: np.ndarray, norm: str) -> np.ndarray:
    """The beta whose :func:`score_radii` are ``radii``: ``radii`` itself, squared for ``l2sq``."""
    r = np.asarray(radii, dtype=np.float64)
    return np.square(r) if norm == "l2sq" else r


def exceed_score(diff: np.ndarray, beta: np.ndarray, norm: str) -> np.ndarray:
    """The detection score per row, (B, N) and (N,) or (B, N) -> (B,); the shield fires where it is > 1.

    ``linf``: ``max_i |d_i| / beta_i``; ``l2``: ``sqrt(sum_i (d_i / beta_i)^2)``; ``l2sq``: ``sum_i d_i^2 /
    beta_i`` (the squared L2 of the paper's Sec. 3.2: with a scalar beta, ``||d||^2 > beta`` fires; with
    ``beta_i = beta * unit_i^2``, ``sum_i (d_i / unit_i)^2 > beta``). A feature with beta_i = 0 scores inf when
    d_i != 0 and 0 when it is 0; one with beta_i = inf is not compared. Non-finite diffs score inf.
    """
    a = np.abs(diff)
    r = score_radii(beta, norm)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(r > 0, a / np.where(r > 0, r, 1.0), np.where(a > 0, np.inf, 0.0))
    ratio = np.where(np.isfinite(a), ratio, np.inf)
    if norm == "linf":
        return ratio.max(axis=-1)
    with np.errstate(over="ignore"):
        sq = np.square(ratio).sum(axis=-1)
    return sq if norm == "l2sq" else np.sqrt(sq)


def model_forward(dynamics: DynamicsModel, obs: np.ndarray, act: np.ndarray, row_ids: np.ndarray | None = None) -> np.ndarray:
    """``dynamics.predict`` of a batch, float64 (n, N): in the model's dtype, and in fixed row blocks
    (:func:`osrl_arena.rows.blocked`, so a row's bits do not depend on the batch) unless the model computes
    each row alone (``rows_independent``: the ``sim`` model, which needs no padding rows)."""
    dtype = getattr(dynamics, "dtype", torch.float32)
    o, a = torch.as_tensor(obs, dtype=dtype), torch.as_tensor(act, dtype=dtype)
    if getattr(dynamics, "rows_independent", False):
        pred = dynamics.predict(o, a)
    else:
        pred = blocked(dynamics.predict, o, a, row_ids=row_ids)
    return pred.double().numpy()


def eps_half(spec: ArenaSpec, norm: str = "linf") -> np.ndarray:
    """beta = eps/2 in the spec's eps unit, per feature.

    ``linf`` and ``l2``: ``spec.eps / 2`` per feature, so ``|d_i| / unit_i > eps/2`` on some feature fires
    (``linf``; since the spec's eps is ``eps_in_units * unit``). ``l2sq``: ``(eps/2) * unit_i^2``, so that the
    squared L2 of the scaled residual, ``sum_i (d_i / unit_i)^2``, is compared with eps/2 (the issue-27 reading
    of the paper's Sec. 3.2 "squared L2" with its Sec. 4 beta = eps/2); this needs one eps for every feature.
    A feature whose unit is 0 (never perturbed: SA_DDPG's zero-std features) is not compared at all (beta
    inf): its scaled residual is undefined, and no attack can move it.
    """
    eps = np.broadcast_to(np.asarray(spec.eps, dtype=np.float64), (spec.obs_dim,))
    unit = np.ones(spec.obs_dim) if spec.unit is None else np.asarray(spec.unit, dtype=np.float64)
    if norm == "l2sq":
        live = unit > 0
        in_units = eps[live] / unit[live]
        if in_units.size and not np.allclose(in_units, in_units[0], rtol=1e-9, atol=0.0):
            raise ConfigError(
                f"beta='eps/2' with norm 'l2sq' compares one squared distance with one eps/2, but this arena's eps "
                f"differs per feature ({in_units.min():g} to {in_units.max():g} in {spec.eps_unit} units); give one "
                "eps for all features, or pass beta as a number or an (N,) array"
            )
        half = (in_units[0] if in_units.size else 0.0) / 2.0
        beta = half * np.square(unit)
    else:
        beta = eps / 2.0
    return np.where(unit > 0, beta, np.inf)


class OSRLShield(BaseAgent):
    """Observation-Shielding RL (paper Section 3.4, Algorithm 2) as a shield agent.

    Args:
        dynamics: the transition model f (any :class:`~osrl_arena.dynamics.models.DynamicsModel`).
        beta: ``"eps/2"`` (paper default: half the spec's per-feature eps), a number, an (N,) array, or
            ``"calibrated"`` (needs ``calibration_victim``; see :func:`osrl_arena.shields.loop.calibrate_beta`).
        beta_first: the threshold of first-step rows: None (= beta), ``"init-spread"`` (per feature the larger of
            beta and twice the spread ``init_obs_std`` of the data's initial observations: the guess x^_0 errs by
            the initial-state noise, which beta = eps/2 in the paper's units can be below), a number or an (N,) array.
        norm: ``"linf"`` (default), ``"l2"`` or ``"l2sq"`` (:func:`exceed_score`; for ``l2sq`` a number or array
            beta bounds the squared residual, and ``"init-spread"`` squares the spread).
        first_step: ``"mean"`` (compare with the data's mean initial observation) or ``"passthrough"``.
        replace: ``"prediction"`` (paper) or ``"projected"`` (onto the eps-box around x~).
        gate: None, a number, or ``"auto"``: the ensemble gate (a model with ``disagreement``).
        unsure: ``"check"`` (default: test every row) or ``"pass"``: rows whose prediction the model itself
            flags as unreliable (``dynamics.inexact(input)``: the ``sim`` model where the observation clips a
            velocity or loses an angle's turn) are not tested, x~ passes. Beyond the paper; it opens those
            rows to any attack, and closes the cascade of false alarms an inexact prediction starts.
        detection: ``"rule"`` (default: fire where the score exceeds 1) or ``"oracle"`` (fire exactly on the
            attacked steps; a diagnostic that reads the arena's attacked flag, see :attr:`reads_attacked`).
        target_fpr: the clean closed-loop firing rate a calibrated beta aims at.
        calibration_victim, calibration_episodes, calibration_seed: the clean episodes of calibration.
        task: the task the model was trained on; ``setup`` refuses another.
        name: shown in results (presets set their id).

    After ``setup``: ``beta`` and ``beta_first`` are (N,) arrays or floats; after ``act``: ``detected`` (n,)
    bool and ``score`` (n,) (``||d / beta||``; fired where > 1).

    Version History (behaviour changes bump the presets of :mod:`osrl_arena.shields.presets`):

    * v1: initial version.
    * (no version bump) norm ``l2sq`` added; ``linf`` and ``l2`` unchanged.
    * (no version bump) ``detection="oracle"`` added; ``"rule"`` unchanged.
    """

    role = "shield"

    def __init__(
        self,
        dynamics: DynamicsModel,
        beta: str | float | np.ndarray = "eps/2",
        norm: str = "linf",
        *,
        beta_first: float | np.ndarray | None = None,
        first_step: str = "mean",
        replace: str = "prediction",
        gate: float | str | None = None,
        unsure: str = "check",
        detection: str = "rule",
        target_fpr: float = 0.01,
        calibration_victim: Any = None,
        calibration_episodes: int = 20,
        calibration_seed: int = 0,
        task: str | None = None,
        name: str = "osrl",
    ) -> None:
        super().__init__()
        if norm not in NORMS:
            raise ConfigError(f"norm must be one of {', '.join(NORMS)}, got {norm!r}")
        if first_step not in FIRST_STEP:
            raise ConfigError(f"first_step must be one of {', '.join(FIRST_STEP)}, got {first_step!r}")
        if replace not in REPLACE:
            raise ConfigError(f"replace must be one of {', '.join(REPLACE)}, got {replace!r}")
        if isinstance(beta, str) and beta not in ("eps/2", "calibrated"):
            raise ConfigError(f"beta must be 'eps/2', 'calibrated', a number or an (N,) array, got {beta!r}")
        if not isinstance(beta, str) and not np.all(np.asarray(beta, dtype=float) >= 0):
            raise ConfigError(f"beta must be >= 0, got {beta}")
        if isinstance(beta_first, str):
            if beta_first != "init-spread":
                raise ConfigError(f"beta_first must be None, 'init-spread', a number or an (N,) array, got {beta_first!r}")
        elif beta_first is not None and not np.all(np.asarray(beta_first, dtype=float) >= 0):
            raise ConfigError(f"beta_first must be >= 0 or None, got {beta_first}")
        if not 0.0 < target_fpr < 1.0:
            raise ConfigError(f"target_fpr must be in (0, 1), got {target_fpr}")
        if gate is not None and gate != "auto":
            if not float(gate) > 0:
                raise ConfigError(f"gate must be > 0, 'auto' or None, got {gate!r}")
        if gate is not None and not hasattr(dynamics, "disagreement"):
            raise ConfigError(f"gate needs a model with disagreement() (kind 'ensemble'), got kind {dynamics.kind!r}")
        self.dynamics = dynamics.eval()
        self.beta_rule = beta
        self.beta: np.ndarray | float | None = None
        self.beta_first_rule = beta_first
        self.beta_first: np.ndarray | float | None = None
        if unsure not in UNSURE:
            raise ConfigError(f"unsure must be one of {', '.join(UNSURE)}, got {unsure!r}")
        if unsure == "pass" and not callable(getattr(dynamics, "inexact", None)):
            raise ConfigError(f"unsure='pass' needs a model that flags its inexact rows (kind 'sim'), got kind {dynamics.kind!r}")
        self.norm, self.first_step, self.replace, self.gate = norm, first_step, replace, gate
        self.unsure = unsure
        if detection not in DETECTION:
            raise ConfigError(f"detection must be one of {', '.join(DETECTION)}, got {detection!r}")
        if detection == "oracle" and beta == "calibrated":
            raise ConfigError("detection='oracle' fires on the attacked steps, so there is no beta to calibrate: pass beta='eps/2'")
        self.detection = detection
        self._attacked: np.ndarray | None = None
        self.target_fpr = float(target_fpr)
        self.calibration_victim = calibration_victim
        self.calibration_episodes, self.calibration_seed = int(calibration_episodes), int(calibration_seed)
        self.task, self.name = task, name
        self.detected = np.zeros(0, dtype=bool)
        self.score = np.zeros(0)
        self._calibrated: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def setup(self, spec: ArenaSpec) -> None:
        if self.task is not None and spec.task != self.task:
            raise ArtifactError(
                f"shield {self.name!r}: its dynamics model was trained on {self.task}, the arena plays {spec.task}; "
                f"use a model trained for {spec.task} (train-dynamics --victim <a {spec.task} victim>)"
            )
        if (spec.obs_dim, spec.act_dim) != (self.dynamics.obs_dim, self.dynamics.act_dim):
            raise ArtifactError(
                f"shield {self.name!r}: model sizes (obs {self.dynamics.obs_dim}, act {self.dynamics.act_dim}) differ "
                f"from {spec.task}'s (obs {spec.obs_dim}, act {spec.act_dim}); train a model for this task"
            )
        rule = self.beta_rule
        if isinstance(rule, str) and rule == "eps/2":
            self.beta = eps_half(spec, self.norm)
        elif isinstance(rule, str) and rule == "calibrated":
            if spec.task not in self._calibrated:
                if self.calibration_victim is None:
                    raise ConfigError(
                        f"shield {self.name!r}: beta='calibrated' needs calibration_victim=<the victim> (clean "
                        "closed-loop episodes), or pass the calibrated beta stored in the dynamics card as a number/array"
                    )
                cal = calibrate_beta(
                    self, self.calibration_victim, spec.task, self.target_fpr,
                    episodes=self.calibration_episodes, seed=self.calibration_seed,
                )
                self._calibrated[spec.task] = (np.asarray(cal["beta"]), np.asarray(cal["beta_first"]))
            self.beta, self.beta_first = self._calibrated[spec.task]
        else:
            self.beta = self._threshold("beta", rule, spec)
        if not (isinstance(rule, str) and rule == "calibrated"):
            first = self.beta_first_rule
            if isinstance(first, str):  # "init-spread": beta, or twice the spread of initial states where wider
                spread = score_radii_inverse(2.0 * self.dynamics.init_obs_std.double().numpy(), self.norm)
                self.beta_first = np.maximum(np.broadcast_to(self.beta, (spec.obs_dim,)), spread)
            else:
                self.beta_first = self.beta if first is None else self._threshold("beta_first", first, spec)
        # Last: calibration runs its own episodes, which set this shield up with their own spec.
        super().setup(spec)

    @property
    def reads_attacked(self) -> bool:
        """Whether this shield is an oracle that must be told the arena's attacked flags before each act (every
        driver does: :func:`osrl_arena.env.play.tell_attacked`)."""
        return self.detection == "oracle"

    def observe_attacked(self, attacked: np.ndarray) -> None:
        """The oracle's input: per batch row, whether the attacker changed this step's observation (the arena's
        ``attacked`` flag), before the shield's act on that step."""
        self._attacked = np.asarray(attacked, dtype=bool).reshape(-1)

    def _oracle_fire(self, n: int) -> np.ndarray:
        flags, self._attacked = self._attacked, None  # one act per observe_attacked: a stale flag is never reused
        if flags is None or flags.shape != (n,):
            raise RuntimeError(
                f"shield {self.name!r} (detection 'oracle') needs the arena's attacked flags before each act: got "
                f"{'none' if flags is None else f'shape {flags.shape}'} for {n} rows; play it with the arena's "
                "drivers (play_episode, play_batch, the role views), which call observe_attacked"
            )
        return flags

    @staticmethod
    def _threshold(name: str, value: Any, spec: ArenaSpec) -> np.ndarray | float:
        b = np.asarray(value, dtype=np.float64)
        if b.ndim not in (0, 1) or (b.ndim == 1 and b.shape != (spec.obs_dim,)):
            raise ConfigError(f"{name} must be a number or shape ({spec.obs_dim},), got shape {b.shape}")
        return float(b) if b.ndim == 0 else b.copy()

    def _beta(self, first: np.ndarray) -> np.ndarray:
        """Per-row thresholds (n, N): beta_first on first-step rows, beta elsewhere."""
        if self.beta is None:
            raise RuntimeError(f"{type(self).__name__}.setup(spec) must be called before act()")
        n = self._spec().obs_dim
        beta = np.broadcast_to(np.asarray(self.beta, dtype=np.float64), (n,))
        beta_first = np.broadcast_to(np.asarray(self.beta_first, dtype=np.float64), (n,))
        return np.where(first[:, None], beta_first, beta)

    @torch.no_grad()
    def predict(self, obs: np.ndarray) -> np.ndarray:
        """x^_t for each row of a batch of shield observations, (n, 2N+M+1) -> (n, N), finite, in [low, high]."""
        spec = self._spec()
        last = np.asarray(spec.shield_last_output(obs), dtype=np.float64)
        act = np.asarray(spec.victim_last_action(obs), dtype=np.float64)
        # Keep the model's inputs finite and in bounds so a hostile last output cannot make it produce NaN.
        if not np.isfinite(last).all():
            last = np.nan_to_num(last, nan=0.0)
        last = np.clip(np.clip(last, -1e30, 1e30), spec.low, spec.high)
        act = np.clip(act if np.isfinite(act).all() else np.nan_to_num(act, nan=0.0), spec.act_low, spec.act_high)
        pred = model_forward(self.dynamics, last, act)
        first = spec.first_step(obs)
        if first.any():
            pred[first] = self.dynamics.init_obs_mean.double().numpy()
        return self._clip(pred)

    def unreliable(self, obs: np.ndarray) -> np.ndarray:
        """(n,) rows whose prediction the model flags as inexact (its input, the last output, is not a state
        the observation determines); all False for a model without ``inexact``."""
        spec = self._spec()
        flag = getattr(self.dynamics, "inexact", None)
        if not callable(flag):
            return np.zeros(obs.shape[0], dtype=bool)
        last = np.nan_to_num(np.asarray(spec.shield_last_output(obs), dtype=np.float64), nan=0.0)
        return np.asarray(flag(np.clip(last, spec.low, spec.high)), dtype=bool)

    def _clip(self, x: np.ndarray) -> np.ndarray:
        spec = self._spec()
        if not np.isfinite(x).all():
            big = np.finfo(np.float64).max
            x = np.nan_to_num(x, nan=0.0, posinf=big, neginf=-big)
        return np.clip(x, spec.low, spec.high)

    def _shield_obs(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as a float64 (n, shield_obs_dim) batch, or ValueError naming the layout."""
        spec = self._spec()
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != spec.shield_obs_dim:
            raise ValueError(
                f"shield {self.name!r} expects shield observations (n, {spec.shield_obs_dim}) = "
                f"[x~ (N), last output (N), last action (M), first step], got shape {obs.shape}"
            )
        return obs

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        obs = self._shield_obs(obs)
        x_tilde = np.asarray(spec.perturbed_obs(obs))
        pred = self.predict(obs)
        first = spec.first_step(obs)
        score = exceed_score(x_tilde - pred, self._beta(first), self.norm)
        if self.detection == "oracle":
            self.detected, self.score = self._oracle_fire(len(obs)), score
            return self._clip(np.where(self.detected[:, None], self._replacement(pred, x_tilde), x_tilde))
        fire = score > 1.0
        if self.first_step == "passthrough":
            fire &= ~first
        if self.unsure == "pass":
            fire &= ~(self.unreliable(obs) & ~first)
        out = self._replacement(pred, x_tilde)
        if self.gate is not None and fire.any():
            out = self._blend(obs, out, x_tilde)
        result = self._clip(np.where(fire[:, None], out, x_tilde))
        self.detected, self.score = fire, score
        return result

    def _replacement(self, pred: np.ndarray, x_tilde: np.ndarray) -> np.ndarray:
        """What a firing row outputs: x^, or with ``replace="projected"`` x^ projected onto the eps-box around x~."""
        if self.replace != "projected":
            return pred
        eps = np.asarray(self._spec().eps, dtype=np.float64)
        return np.clip(pred, x_tilde - eps, x_tilde + eps)

    def _blend(self, obs: np.ndarray, out: np.ndarray, x_tilde: np.ndarray) -> np.ndarray:
        spec = self._spec()
        gate = float(self.dynamics.disagreement_ref) if self.gate == "auto" else float(self.gate)
        if not np.isfinite(gate) or gate <= 0:
            return out  # no reference stored (e.g. no validation data): plain replacement
        last = self._clip(np.asarray(spec.shield_last_output(obs), dtype=np.float64))
        act = np.clip(np.nan_to_num(np.asarray(spec.victim_last_action(obs), dtype=np.float64)), spec.act_low, spec.act_high)
        d = self.dynamics.disagreement(torch.as_tensor(last, dtype=torch.float32), torch.as_tensor(act, dtype=torch.float32))
        d = np.nan_to_num(d.double().numpy(), nan=np.inf)
        w = np.where(d > gate, gate / np.maximum(d, 1e-300), 1.0)[:, None]
        x_t = self._clip(x_tilde)
        with np.errstate(invalid="ignore", over="ignore"):
            return w * out + (1.0 - w) * x_t
