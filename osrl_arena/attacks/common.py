"""Shared machinery of the gradient attacks: objective, feasible box, float-exact repair, projected ascent.

Units. An attacker's action ``a`` lives in ``[-1, 1]^N`` and the arena perturbs ``x~ = x + eps * a``
(:mod:`osrl_arena.agents`). Every attack here works in these *a-units*: the eps-ball is the box
``[-1, 1]^N``, the observation bounds become the box ``[(low - x) / eps, (high - x) / eps]``, and their
intersection is the box ``[lo, hi]`` that :func:`ball_box` returns. A gradient in a-units is ``eps`` times
the gradient in raw units, so its sign is the same wherever ``eps > 0``.

Exactness. The arena's perturbed observation is computed in float64 as ``x + eps * a``. Because
``fl(x + fl(eps * a)) - x`` can exceed ``eps`` by one rounding step (``x = 1, eps = 0.1, a = 1``),
:func:`repair` shrinks each feature of ``a`` toward a feasible anchor (bisection along the segment) until
``|x~ - x| <= eps`` and ``low <= x~ <= high`` hold *exactly* in float64. Rows whose true observation is
already outside ``[low, high]`` are only held to the eps-ball (no point of the ball may be in bounds).

Randomness. Each :class:`GradientAttack` draws one ``uniform(-1, 1, N)`` vector per env row per
``act()`` call from that row's ``np.random.Generator`` (made in ``reset(seeds)``), whether or not the row
may be attacked, so a row's perturbations depend only on its own seed and observations, never on the
batch it is stepped in or on the schedule.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.errors import ArenaError, ConfigError
from osrl_arena.rows import blocked

OBJECTIVES = ("critic", "action", "critic+action")

Projection = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------------------------- checks


def check_victim(victim: Any, objective: str) -> None:
    """Raise :class:`ConfigError` unless ``victim`` can be attacked with ``objective``."""
    if objective not in OBJECTIVES:
        raise ConfigError(f"objective must be one of {', '.join(map(repr, OBJECTIVES))}, got {objective!r}")
    actor = getattr(victim, "actor", None)
    if not callable(actor):
        raise ConfigError(
            f"the victim must have an `actor` torch module mapping float32 obs (B, N) to actions (B, M); "
            f"got {type(victim).__name__} with actor={actor!r}. Load it with osrl_arena.victims."
        )
    if objective in ("critic", "critic+action") and getattr(victim, "critic", None) is None:
        raise ConfigError(
            "objective='critic' needs a victim with a critic Q(obs, act), but victim.critic is None: "
            "use objective='action' (or the *-action attack), or load the victim with its critic"
        )


def split_attacker_obs(obs: np.ndarray, spec: ArenaSpec, who: str) -> tuple[np.ndarray, np.ndarray]:
    """``(x (n, N) float64, allowed (n,) bool)`` from a batch of attacker observations."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != spec.attacker_obs_dim:
        raise ArenaError(
            f"{who}.act expected attacker observations of shape (n_envs, {spec.attacker_obs_dim}) = "
            f"[x_t ({spec.obs_dim}), t/T, budget left, allowed], got shape {obs.shape}; "
            "pass a 2-D batch (use obs[None] for one env)"
        )
    return spec.true_obs(obs), spec.attack_allowed(obs)


def _f64(v: np.ndarray | float, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))


# ------------------------------------------------------------------------------------------ geometry


def ball_box(x: np.ndarray, spec: ArenaSpec) -> tuple[np.ndarray, np.ndarray]:
    """The box ``[lo, hi]`` (a-units, each (R, N)) of actions keeping ``x + eps * a`` in the eps-ball and bounds.

    Features with ``eps == 0`` get ``lo = hi = 0``. Where ``x`` is outside the bounds by more than eps the box
    degenerates to the ball's face nearest the bounds.
    """
    n = spec.obs_dim
    eps, low, high = _f64(spec.eps, n), _f64(spec.low, n), _f64(spec.high, n)
    pos = eps > 0
    safe = np.where(pos, eps, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        lo = np.where(pos, (low - x) / safe, 0.0)
        hi = np.where(pos, (high - x) / safe, 0.0)
    return np.clip(lo, -1.0, 1.0), np.clip(hi, -1.0, 1.0)


def random_start(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Map uniform draws ``u`` in [-1, 1] to uniform points of the box ``[lo, hi]`` (identity-like for [-1, 1])."""
    return np.clip(lo + (u + 1.0) * 0.5 * (hi - lo), lo, hi)


def _feasible(
    a: np.ndarray,
    x: np.ndarray,
    eps: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    centers: np.ndarray | None,
    radii: np.ndarray | None,
) -> np.ndarray:
    xt = x + eps * a
    ok = np.abs(xt - x) <= eps
    inb = (x >= low) & (x <= high)
    ok &= ~inb | ((xt >= low) & (xt <= high))
    if centers is not None:
        ok &= np.abs(xt - centers) <= radii
    return ok


def repair(
    a: np.ndarray,
    x: np.ndarray,
    spec: ArenaSpec,
    anchor: np.ndarray | None = None,
    centers: np.ndarray | None = None,
    radii: np.ndarray | None = None,
    iters: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Make ``x + eps * a`` satisfy the eps-ball, the bounds (and ``|x~ - centers| <= radii``) exactly in float64.

    Each infeasible feature is moved toward ``anchor`` (default 0, which is always feasible for ball and
    bounds) along the segment, by bisection: the constraints are intervals of ``x~`` and ``x~`` is monotone
    along the segment, so the feasible part of the segment is a prefix. Returns ``(a, ok)`` where ``ok``
    (R,) is False for rows whose anchor itself is infeasible; those rows are set to 0.
    """
    n = spec.obs_dim
    shape = a.shape
    eps = np.broadcast_to(_f64(spec.eps, n), shape)
    low = np.broadcast_to(_f64(spec.low, n), shape)
    high = np.broadcast_to(_f64(spec.high, n), shape)
    a = np.where(np.isnan(a), 0.0, np.clip(a, -1.0, 1.0))
    a = np.where(eps > 0, a, 0.0)
    anc = np.zeros(shape) if anchor is None else np.broadcast_to(anchor, shape)
    cen = None if centers is None else np.broadcast_to(centers, shape)
    rad = None if radii is None else np.broadcast_to(radii, shape)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ~_feasible(a, x, eps, low, high, cen, rad)
        if not bad.any():
            return a, np.ones(shape[0], dtype=bool)
        sub = (x[bad], eps[bad], low[bad], high[bad], None if cen is None else cen[bad], None if rad is None else rad[bad])
        a_b, anc_b = a[bad], anc[bad]
        anchor_ok = _feasible(anc_b, *sub)
        t_lo = _segment_bisection(a_b, anc_b, sub, iters)
        fixed = anc_b + t_lo * (a_b - anc_b)
    a = a.copy()
    a[bad] = np.where(anchor_ok, fixed, 0.0)
    rows_ok = np.ones(shape[0], dtype=bool)
    rows_ok[np.nonzero(bad)[0][~anchor_ok]] = False
    a[~rows_ok] = 0.0
    return a, rows_ok


#: The spacing of float64 in [0.5, 1): after 53 halvings of [0, 1] the bisection's ends are neighbouring
#: multiples of it.
_ULP_BELOW_ONE = 2.0**-53
#: 1 - k * 2**-53 >= 0.5 for every k <= 2**52.
_MAX_K = 2**52


def _segment_bisection(a: np.ndarray, anc: np.ndarray, sub: tuple, iters: int) -> np.ndarray:
    """The bisection of :func:`repair`: per entry, the ``t`` that ``iters`` halvings of ``[0, 1]`` end at on the
    segment ``anc + t (a - anc)``, bit for bit, found in a few dozen evaluations instead of ``iters``.

    Feasibility along the segment is a prefix (the constraints are intervals of ``x~``, monotone in ``t``).
    After 53 halvings the ends are neighbouring multiples of 2**-53; once they are, a midpoint rounds back onto
    one of them, except that ``(1 - 2**-53 + 1) / 2`` rounds to 1, so the 54th halving tries ``t = 1`` itself.
    Hence with ``iters >= 54`` the answer is 1 if ``1 - 2**-53`` and 1 are feasible, else the largest feasible
    ``t = 1 - k 2**-53`` when that is >= 0.5: the smallest feasible ``k``, found by galloping (k = 1, 2, 4, ...)
    and then halving the last gap. Entries whose answer is below 0.5 run the halvings themselves.
    """
    t_lo = np.zeros(a.shape)
    todo = np.ones(a.shape, dtype=bool)

    def feasible_at(t: np.ndarray | float, idx: np.ndarray) -> np.ndarray:
        return _feasible(anc[idx] + t * (a[idx] - anc[idx]), *(None if v is None else v[idx] for v in sub))

    if iters >= 54 and a.size:
        bad_k = np.zeros(a.shape, dtype=np.int64)  # k known infeasible (0 stands for t = 1, never needed)
        good_k = np.zeros(a.shape, dtype=np.int64)  # smallest k known feasible (0: none yet)
        k, idx = 1, np.flatnonzero(todo)
        while len(idx) and k <= _MAX_K:
            f = feasible_at(1.0 - k * _ULP_BELOW_ONE, idx)
            good_k[idx[f]] = k
            bad_k[idx[~f]] = k
            idx = idx[~f]
            k *= 2
        found = np.flatnonzero(good_k)
        lo_k, hi_k = bad_k[found], good_k[found]
        while True:
            gap = np.flatnonzero(hi_k - lo_k > 1)
            if not len(gap):
                break
            mid = (lo_k[gap] + hi_k[gap]) // 2
            f = feasible_at(1.0 - mid * _ULP_BELOW_ONE, found[gap])
            hi_k[gap[f]] = mid[f]
            lo_k[gap[~f]] = mid[~f]
        t_lo[found] = 1.0 - hi_k * _ULP_BELOW_ONE
        top = found[hi_k == 1]
        if len(top):
            t_lo[top[feasible_at(1.0, top)]] = 1.0
        todo[found] = False
    idx = np.flatnonzero(todo)
    if len(idx):
        a_r, anc_r, sub_r = a[idx], anc[idx], tuple(None if v is None else v[idx] for v in sub)
        lo, hi = np.zeros(len(idx)), np.ones(len(idx))
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            f = _feasible(anc_r + mid * (a_r - anc_r), *sub_r)
            lo = np.where(f, mid, lo)
            hi = np.where(f, hi, mid)
        t_lo[idx] = lo
    return t_lo


def finalize(a: np.ndarray, x: np.ndarray, spec: ArenaSpec) -> np.ndarray:
    """Last safety net of every attack: finite, in [-1, 1], eps-ball and bounds exact (see module docstring)."""
    a = np.where(np.isfinite(a), a, 0.0)
    a[~np.isfinite(x).all(axis=1)] = 0.0
    return repair(a, np.nan_to_num(x), spec)[0]


# ----------------------------------------------------------------------------------------- objective


def _device_of(module: Any) -> torch.device:
    try:
        return next(module.parameters()).device
    except (AttributeError, StopIteration, TypeError):
        return torch.device("cpu")


class Objective:
    """The quantity an attack maximises, batched over rows and differentiable in the perturbation.

    * ``critic``: ``J(a) = -Q(x, pi(x + eps * a))`` -- the critic sees the *true* state, the actor the
      perturbed one (SA-DDPG's critic attack, Zhang et al. 2020, Sec. 6).
    * ``action``: ``J(a) = || (pi(x + eps * a) - pi(x)) / s ||^2`` with ``s`` the half-range of each action
      dimension, so every action dimension counts relative to its range (SA-DDPG divides by the action std:
      pass ``action_scale``).
    * ``critic+action``: ``J(a) = -(1 - r) Q(x, pi(x~)) + r mean_j ((pi(x~) - pi(x)) / s)_j^2`` with ``r`` the
      ``ratio`` (SA_DDPG's RS+MAD attack, ``sarsa_action_ratio``).

    ``critic`` replaces the victim's critic (e.g. a robust-Sarsa Q of the victim's policy).
    """

    def __init__(
        self,
        victim: Any,
        kind: str,
        spec: ArenaSpec,
        *,
        critic: Any = None,
        action_scale: np.ndarray | None = None,
        ratio: float = 0.5,
    ) -> None:
        check_victim(victim, kind if critic is None else "action")
        if kind not in OBJECTIVES:
            raise ConfigError(f"objective must be one of {', '.join(map(repr, OBJECTIVES))}, got {kind!r}")
        if not 0.0 <= ratio <= 1.0:
            raise ConfigError(f"ratio must be in [0, 1], got {ratio!r}")
        self.kind = kind
        self.ratio = float(ratio)
        self.actor = victim.actor
        self.critic = critic if critic is not None else getattr(victim, "critic", None)
        self.device = _device_of(self.actor)
        self.eps = _f64(spec.eps, spec.obs_dim).copy()
        if action_scale is None:
            half = (np.asarray(spec.act_high, float) - np.asarray(spec.act_low, float)) / 2
        else:
            half = np.broadcast_to(np.asarray(action_scale, float), (spec.act_dim,))
        half = np.where(np.isfinite(half) & (half > 0), half, 1.0)
        self._scale = torch.as_tensor(half, dtype=torch.float32, device=self.device)
        self._check(spec)

    def _check(self, spec: ArenaSpec) -> None:
        n, m = spec.obs_dim, spec.act_dim
        probe = torch.zeros(1, n, device=self.device)
        try:
            with torch.no_grad():
                act = self.actor(probe)
                q = self.critic(probe, act) if self.kind != "action" else None
        except RuntimeError as err:
            raise ConfigError(
                f"the victim does not accept observations of task {spec.task} (shape (1, {n})): {err}; "
                "is the victim trained on this task?"
            ) from err
        if tuple(act.shape) != (1, m):
            raise ConfigError(
                f"victim.actor maps (1, {n}) observations to shape {tuple(act.shape)}, expected (1, {m}) for "
                f"task {spec.task}; is the victim trained on this task?"
            )
        if q is not None and q.numel() != 1:
            raise ConfigError(f"victim.critic must return Q of shape (B, 1), got {tuple(q.shape)} for B = 1")

    def reference(self, x: np.ndarray, row_ids: np.ndarray | None = None) -> torch.Tensor:
        """Per-row constant of the objective: the clean state (critic), the clean action (action), or both
        side by side (critic+action). ``row_ids``: the rows' positions in the agent's batch (see
        :func:`osrl_arena.rows.blocked`; default ``0..R-1``)."""
        x32 = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        if self.kind == "critic":
            return x32
        with torch.no_grad():
            clean = blocked(self.actor, x32, row_ids=row_ids)
        return clean if self.kind == "action" else torch.cat([x32, clean], dim=-1)

    def evaluate(
        self, x: np.ndarray, a: np.ndarray, ref: torch.Tensor, grad: bool = True, row_ids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``J`` (R,) at ``x + eps * a`` and, with ``grad``, ``dJ/da`` (R, N): one batched forward/backward.

        ``row_ids``: the rows' positions in the agent's batch (:func:`osrl_arena.rows.blocked`), so a row's
        numbers never depend on which other rows are evaluated with it. Non-finite objective values become
        ``-inf`` and NaN gradient entries 0 (a saturated or overflowing victim gives no direction).
        """
        xt = torch.as_tensor(x + self.eps * a, dtype=torch.float32, device=self.device)
        if grad:
            xt.requires_grad_(True)
        with torch.enable_grad() if grad else torch.no_grad():
            act = blocked(self.actor, self.perceived(xt, row_ids), row_ids=row_ids)
            j = self.value(act, ref, row_ids)
            # autograd.grad, not backward(): leaves the victim's parameter .grad untouched. Rows are
            # independent, so the gradient of the sum is every row's own gradient.
            g = torch.autograd.grad(j.sum(), xt)[0] if grad else None
        values = j.detach().double().cpu().numpy()
        values = np.where(np.isfinite(values), values, -np.inf)
        if g is None:
            return values, None
        g_np = g.double().cpu().numpy() * self.eps
        return values, np.where(np.isnan(g_np), 0.0, g_np)

    def perceived(self, xt: torch.Tensor, row_ids: np.ndarray | None) -> torch.Tensor:
        """What the victim acts on when the arena shows it ``xt`` (R, N), differentiably: ``xt`` itself (a
        subclass attacking through a shield maps it through the shield)."""
        return xt

    def value(self, act: torch.Tensor, ref: torch.Tensor, row_ids: np.ndarray | None) -> torch.Tensor:
        """``J`` (R,) from the victim's actions ``act`` (R, M) at the perturbed states and :meth:`reference`."""
        if self.kind == "critic":
            return -blocked(self.critic, ref, act, row_ids=row_ids).reshape(-1)
        if self.kind == "action":
            return (((act - ref) / self._scale) ** 2).sum(dim=-1)
        n = ref.shape[1] - act.shape[1]
        q = blocked(self.critic, ref[:, :n], act, row_ids=row_ids).reshape(-1)
        mad = (((act - ref[:, n:]) / self._scale) ** 2).mean(dim=-1)
        return -(1.0 - self.ratio) * q + self.ratio * mad


# --------------------------------------------------------------------------------------------- ascent


@dataclass
class AscentResult:
    """What an attack core returns for R rows.

    Attributes:
        a: (R, N) the chosen perturbation, a-units.
        value: (R,) the objective at ``a`` (None if not asked for).
        value_at_zero: (R,) the objective at ``a = 0`` where the core evaluated it, else None.
    """

    a: np.ndarray
    value: np.ndarray | None = None
    value_at_zero: np.ndarray | None = None


def _keep_better(best_a: np.ndarray, best_j: np.ndarray, a: np.ndarray, j: np.ndarray) -> None:
    better = j > best_j  # strict: ties keep the earlier point; -inf never wins
    best_a[better] = a[better]
    best_j[better] = j[better]


def projected_ascent(
    objective: Objective,
    x: np.ndarray,
    a0: np.ndarray,
    project: Projection,
    steps: int,
    step: float,
    fgsm_origin: str,
    zero_ok: np.ndarray | None = None,
    row_ids: np.ndarray | None = None,
    ref: torch.Tensor | None = None,
) -> AscentResult:
    """Projected signed-gradient ascent of ``objective`` from ``a0``, keeping the best point evaluated.

    The FGSM point ``project(origin + sign(dJ/da(origin)))`` (origin 0 or ``a0``, per ``fgsm_origin``) is
    evaluated too, so the result's objective is never below FGSM's from the same origin. With origin 0 the
    point 0 is a candidate on rows where ``zero_ok``. Each step is one batched forward/backward over the
    rows (plus, once, the FGSM point in the same batch); ``row_ids`` as for :meth:`Objective.evaluate`;
    ``ref``: the objective's per-row constant, if not ``objective.reference(x, row_ids)``.
    """
    r = x.shape[0]
    ids = np.arange(r) if row_ids is None else np.asarray(row_ids)
    ref = objective.reference(x, ids) if ref is None else ref
    a = project(a0)
    best_a, best_j = a.copy(), np.full(r, -np.inf)
    j_zero = None
    pending = None
    if fgsm_origin == "zero":
        # Every row at its own position, as in FGSM's own call: the FGSM point here is bit-identical to FGSM's.
        j_zero, g_zero = objective.evaluate(x, np.zeros_like(a), ref, grad=True, row_ids=ids)
        pending = project(np.sign(g_zero))
        if zero_ok is not None:
            _keep_better(best_a, best_j, np.zeros_like(a), np.where(zero_ok, j_zero, -np.inf))
    for k in range(steps + 1):
        pts = [a] if pending is None else [a, pending]
        m = len(pts)
        xs = np.concatenate([x] * m)
        refs = torch.cat([ref] * m)
        j, g = objective.evaluate(xs, np.concatenate(pts), refs, grad=k < steps, row_ids=np.concatenate([ids] * m))
        _keep_better(best_a, best_j, a, j[:r])
        if pending is not None:
            _keep_better(best_a, best_j, pending, j[r:])
            pending = None
        if k == 0 and fgsm_origin == "start":
            pending = project(a + np.sign(g[:r]))
        if k < steps:
            a = project(a + step * np.sign(g[:r]))
    return AscentResult(best_a, best_j, j_zero)


# ------------------------------------------------------------------------------------------- agents


class GradientAttack(BaseAgent):
    """Base of the white-box attacks: validation, per-row randomness, masking and the final repair.

    Subclasses implement :meth:`attack_rows` on the rows that may be attacked (``row_ids``: their positions
    in the batch, which every objective evaluation passes on to :func:`osrl_arena.rows.blocked`).
    """

    role = "attacker"
    #: The :class:`Objective` (sub)class the attack maximises.
    objective_class: type[Objective] = Objective

    def __init__(self, victim: Any, objective: str) -> None:
        super().__init__()
        check_victim(victim, objective)
        self.victim = victim
        self.objective = objective
        self._obj: Objective | None = None

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        self._obj = self.objective_class(self.victim, self.objective, spec, **self.objective_options())

    def objective_options(self) -> dict[str, Any]:
        """Keyword arguments of this attack's :class:`Objective` (another critic, action scale, ratio)."""
        return {}

    def _objective(self) -> Objective:
        self._spec()
        assert self._obj is not None  # set in setup(), which _spec() checked
        return self._obj

    def draw(self, n: int) -> np.ndarray:
        """This step's uniform draws, (n, N): one ``uniform(-1, 1, N)`` per row from the row's generator."""
        return self._uniform((self._spec().obs_dim,), n)

    def attack_rows(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, values: bool = False,
        row_ids: np.ndarray | None = None,
    ) -> AscentResult:
        raise NotImplementedError  # pragma: no cover - abstract

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._attack(obs, self.attack_rows)

    def _attack(self, obs: np.ndarray, core: Callable[..., AscentResult]) -> np.ndarray:
        """``core(x, lo, hi, u, row_ids=...)`` on the rows that may be attacked; the rest stay 0."""
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, type(self).__name__)
        u = self.draw(x.shape[0])
        a = np.zeros_like(x)
        rows = allowed & np.isfinite(x).all(axis=1)
        if rows.any():
            xr = x[rows]
            lo, hi = ball_box(xr, spec)
            a[rows] = core(xr, lo, hi, u[rows], row_ids=np.flatnonzero(rows)).a
        return finalize(a, x, spec)


class InBounds(BaseAgent):
    """Wrap any attacker so its action is zero where not allowed and keeps ``x + eps * a`` in ball and bounds.

    Used for the random attackers of :mod:`osrl_arena.agents` (which ignore the schedule and the bounds) and
    for learned attackers. Uniform noise clipped this way puts the clipped mass on the bounds.
    """

    role = "attacker"

    def __init__(self, inner: Any) -> None:
        super().__init__()
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        self.inner.setup(spec)

    def reset(self, seeds: Any) -> None:
        self.inner.reset(seeds)

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        self.inner.reset_rows(rows, seeds)

    def observe(self, info: dict[str, Any]) -> None:
        observe = getattr(self.inner, "observe", None)
        if observe is not None:
            observe(info)

    def act(self, obs: np.ndarray) -> np.ndarray:
        spec = self._spec()
        x, allowed = split_attacker_obs(obs, spec, self.name)
        a = np.asarray(self.inner.act(obs), dtype=np.float64)
        if a.shape != x.shape:
            raise ArenaError(f"attacker {self.name!r} returned shape {a.shape}, expected {x.shape} (n_envs, obs_dim)")
        a = np.where(np.isfinite(a), a, 0.0)
        a[~allowed] = 0.0
        lo, hi = ball_box(np.nan_to_num(x), spec)
        return finalize(np.clip(a, lo, hi), x, spec)
