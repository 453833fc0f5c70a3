"""Fitting the transition models (paper Algorithm 1, line 6: supervised learning on (x_t, a_t, x_{t+1})).

Deterministic for a given seed: all randomness (initial weights, bootstrap resamples, minibatch order)
comes from one ``torch.Generator``; run with one torch thread (the CLI sets it) for bit-identical results.

Resumable: given a ``checkpoint`` path, :func:`fit` writes its whole state there after every epoch (the model,
Adam's state, the generator's state, the best weights so far, the early-stopping counters and the finished
phases' logs), as plain tensors and numbers by ``torch.save``, read back with ``torch.load(weights_only=True)``
(:func:`osrl_arena.checkpoints.load_tensor_file`). A fit killed at any moment and called again with the same
data, seed and config continues from the last epoch written and ends with the same weights, bit for bit, as
one never stopped.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from osrl_arena.checkpoints import load_tensor_file, save_tensor_file

from osrl_arena.dynamics.data import Transitions
from osrl_arena.dynamics.models import (
    KINDS,
    DynamicsModel,
    EnsembleDynamics,
    LinearDynamics,
    MLPDynamics,
    MultistepDynamics,
)


@dataclass(frozen=True)
class FitConfig:
    """Hyper-parameters of the neural models (the linear model has none).

    Attributes:
        hidden: hidden layer sizes (the paper's two-layer network: 256-256).
        lr: Adam learning rate.
        batch_size: minibatch size.
        max_epochs: epochs at most (one epoch = one pass over the training transitions).
        patience: stop after this many epochs without a better validation loss; the best weights are kept.
        weight_decay: Adam's L2 penalty.
        members: ensemble size k.
        horizon: H, the rollout length of ``multistep`` training.
        multistep_lr: learning rate of the multistep fine-tuning (after 1-step pre-training).
        multistep_epochs: epochs at most of the multistep fine-tuning.
        grad_clip: gradient-norm clip of the rollout training (backpropagation through H steps).
    """

    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    batch_size: int = 256
    max_epochs: int = 100
    patience: int = 10
    weight_decay: float = 0.0
    members: int = 5
    horizon: int = 10
    multistep_lr: float = 3e-4
    multistep_epochs: int = 50
    grad_clip: float = 10.0

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_epochs", "patience", "members", "horizon", "multistep_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "multistep_lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of sizes >= 1, got {self.hidden}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def _std(x: torch.Tensor) -> torch.Tensor:
    # A constant feature (std 0) would divide by zero; 1 leaves it unscaled.
    s = x.std(dim=0, unbiased=False) if x.shape[0] > 1 else torch.ones(x.shape[1])
    return torch.where(s > 1e-6 * (1.0 + x.abs().mean(dim=0)), s, torch.ones_like(s))


def _set_data_statistics(model: DynamicsModel, train: Transitions) -> None:
    obs, act, nxt, init = _t(train.obs), _t(train.act), _t(train.next_obs), _t(train.initial_obs)
    model.set_statistics(
        obs_mean=obs.mean(0), obs_std=_std(obs), act_mean=act.mean(0), act_std=_std(act),
        delta_mean=(nxt - obs).mean(0), delta_std=_std(nxt - obs), init_obs_mean=init.mean(0),
        # A fixed initial state (std 0) would make any float rounding a first-step alarm: floor it.
        init_obs_std=torch.clamp(init.std(0, unbiased=False), min=1e-6) + 1e-6 * init.mean(0).abs(),
    )


@torch.no_grad()
def _set_residual_std(model: DynamicsModel, val: Transitions) -> None:
    as_model = lambda x: torch.as_tensor(np.asarray(x), dtype=model.dtype)  # noqa: E731
    res = model.predict(as_model(val.obs), as_model(val.act)) - as_model(val.next_obs)
    std = res.pow(2).mean(0).sqrt() if len(val) else torch.ones(model.obs_dim)
    # A perfectly predicted feature would give beta_i = 0 in a calibrated shield: floor it.
    model.set_statistics(residual_std=torch.clamp(std, min=1e-6) if len(val) else std)


def _check_data(train: Transitions, val: Transitions) -> None:
    if len(train) == 0:
        raise ValueError("no training transitions: collect more episodes (or fewer validation/test ones)")
    if val.obs_dim != train.obs_dim or val.act_dim != train.act_dim:
        raise ValueError(
            f"train and validation data differ in size: obs {train.obs_dim} vs {val.obs_dim}, "
            f"act {train.act_dim} vs {val.act_dim}"
        )


def fit_linear(train: Transitions, val: Transitions) -> LinearDynamics:
    """x^ = A x + B a + c by least squares (float64 SVD, minimum-norm where the data are rank-deficient)."""
    _check_data(train, val)
    n, m = train.obs_dim, train.act_dim
    design = np.hstack([train.obs, train.act, np.ones((len(train), 1))]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(design, train.next_obs.astype(np.float64), rcond=None)  # (N+M+1, N)
    model = LinearDynamics(n, m)
    with torch.no_grad():
        model.A.copy_(_t(coef[:n].T))
        model.B.copy_(_t(coef[n : n + m].T))
        model.c.copy_(_t(coef[n + m]))
    _set_data_statistics(model, train)
    _set_residual_std(model, val if len(val) else train)
    return model


#: The format of a fit's checkpoint file.
FIT_FORMAT = "osrl_arena dynamics fit checkpoint v1"


class _FitCheckpoint:
    """The state of a fit between epochs, in one file (or nowhere when ``path`` is None).

    The file holds one phase's state (``one_step`` or ``multistep``), whether that phase stopped, and the
    logs of the phases before it. A file of another kind, seed or config is refused: it is another fit.
    """

    def __init__(self, path: Path | None, identity: dict[str, Any]) -> None:
        self.path, self.identity = path, identity
        self.remedy = f"delete {path} to fit this model again from epoch 0"
        self.state: dict[str, Any] | None = None
        if path is not None and path.is_file():
            state = load_tensor_file(path, self.remedy)
            from osrl_arena.errors import ArtifactError

            if not isinstance(state, dict) or state.get("format") != FIT_FORMAT:
                raise ArtifactError(f"{path} is not a {FIT_FORMAT!r} file; {self.remedy}")
            if state.get("identity") != identity:
                raise ArtifactError(f"{path} holds the fit of {state.get('identity')}, this one is {identity}; "
                                    f"{self.remedy}")
            self.state = state

    def resume(self, phase: str) -> dict[str, Any] | None:
        """The saved state of ``phase``, if the file is at that phase."""
        return self.state if self.state is not None and self.state["phase"] == phase else None

    def past(self, phase: str) -> dict[str, Any] | None:
        """The log of ``phase`` if the file is at a later phase (``phase`` finished), else None."""
        return None if self.state is None else self.state["logs"].get(phase)

    def save(self, phase: str, logs: dict[str, Any], gen: torch.Generator, **state: Any) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        save_tensor_file(self.path, {"format": FIT_FORMAT, "identity": self.identity, "phase": phase,
                                     "logs": logs, "generator": gen.get_state(), **state})


def _member_losses(model: MLPDynamics, obs: torch.Tensor, act: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-member MSE of the normalised delta: inputs (k, B, .) or (B, .) -> (k,)."""
    pred = model.normalised_delta(obs, act)
    return (pred - target).pow(2).mean(dim=(-2, -1))


def _snapshot_members(model: MLPDynamics, best: list[torch.Tensor], improved: torch.Tensor) -> None:
    with torch.no_grad():
        for p, b in zip(model.parameters(), best):
            b[improved] = p[improved]


def _fit_one_step(model: MLPDynamics, train: Transitions, val: Transitions, cfg: FitConfig,
                  gen: torch.Generator, bootstrap: bool, ck: _FitCheckpoint) -> dict:
    """Adam on the normalised-delta MSE, every member on its own minibatches, early stopping per member."""
    obs, act, nxt = _t(train.obs), _t(train.act), _t(train.next_obs)
    target = (nxt - obs - model.delta_mean) / model.delta_std
    v_obs, v_act, v_nxt = _t(val.obs), _t(val.act), _t(val.next_obs)
    v_target = (v_nxt - v_obs - model.delta_mean) / model.delta_std
    k, size = model.members, len(train)
    if bootstrap:
        resample = torch.randint(0, size, (k, size), generator=gen)
    else:
        resample = torch.arange(size).expand(k, size)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    best = [p.detach().clone() for p in model.parameters()]
    best_loss = torch.full((k,), float("inf"))
    stale = torch.zeros(k, dtype=torch.long)
    epochs, stopped = 0, False
    saved = ck.resume("one_step")
    if saved is not None:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        gen.set_state(saved["generator"])
        best, best_loss, stale = list(saved["best"]), saved["best_loss"], saved["stale"]
        epochs, stopped = int(saved["epochs"]), bool(saved["stopped"])
        if bootstrap:
            resample = saved["resample"]
    while epochs < cfg.max_epochs and not stopped:
        epochs += 1
        order = torch.stack([resample[j][torch.randperm(size, generator=gen)] for j in range(k)])
        model.train()
        for start in range(0, size, cfg.batch_size):
            idx = order[:, start : start + cfg.batch_size]  # (k, B)
            loss = _member_losses(model, obs[idx], act[idx], target[idx]).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            v_loss = _member_losses(model, v_obs, v_act, v_target) if len(val) else torch.zeros(k)
        improved = v_loss < best_loss if len(val) else torch.ones(k, dtype=torch.bool)
        _snapshot_members(model, best, improved)
        best_loss = torch.where(improved, v_loss, best_loss)
        stale = torch.where(improved, torch.zeros_like(stale), stale + 1)
        stopped = bool((stale >= cfg.patience).all())
        ck.save("one_step", {}, gen, model=model.state_dict(), opt=opt.state_dict(), best=best, best_loss=best_loss,
                stale=stale, epochs=epochs, stopped=stopped, **({"resample": resample} if bootstrap else {}))
    with torch.no_grad():
        for p, b in zip(model.parameters(), best):
            p.copy_(b)
    return {"epochs": epochs, "val_loss": best_loss.tolist()}


def rollout_windows(data: Transitions, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Start indices (S,) and a validity mask (S, H) of H-step windows inside episodes.

    A window from transition i covers i..i+H-1; steps past the episode's end are masked out, so short
    episodes (random-policy ones last a few steps) still contribute their first steps.
    """
    ep = torch.as_tensor(data.episode)
    size = len(data)
    offsets = torch.arange(horizon)
    idx = torch.arange(size).unsqueeze(1) + offsets  # (S, H)
    inside = idx < size
    idx_c = idx.clamp(max=size - 1)
    mask = inside & (ep[idx_c] == ep.unsqueeze(1))
    return torch.arange(size), mask


def _rollout_loss(model: MLPDynamics, obs: torch.Tensor, act: torch.Tensor, nxt: torch.Tensor,
                  starts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over valid steps of the squared error of an H-step open-loop rollout, in delta-std units."""
    horizon = mask.shape[1]
    idx = (starts.unsqueeze(1) + torch.arange(horizon)).clamp(max=obs.shape[0] - 1)
    pred = model.rollout(obs[starts], act[idx])  # (S, H, N)
    err = ((pred - nxt[idx]) / model.delta_std).pow(2).mean(dim=-1)  # (S, H)
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def _fit_multistep(model: MultistepDynamics, train: Transitions, val: Transitions, cfg: FitConfig,
                   gen: torch.Generator, ck: _FitCheckpoint, logs: dict[str, Any]) -> dict:
    """Fine-tune through H-step open-loop rollouts; early stopping on the validation rollout loss."""
    obs, act, nxt = _t(train.obs), _t(train.act), _t(train.next_obs)
    starts, mask = rollout_windows(train, model.horizon)
    v_obs, v_act, v_nxt = _t(val.obs), _t(val.act), _t(val.next_obs)
    v_starts, v_mask = rollout_windows(val, model.horizon) if len(val) else (None, None)

    def val_loss() -> float:
        if v_starts is None:
            return 0.0
        with torch.no_grad():
            return float(_rollout_loss(model, v_obs, v_act, v_nxt, v_starts, v_mask))

    opt = torch.optim.Adam(model.parameters(), lr=cfg.multistep_lr, weight_decay=cfg.weight_decay)
    saved = ck.resume("multistep")
    if saved is None:
        best_state = copy.deepcopy(model.state_dict())
        best, stale, epochs, stopped = val_loss(), 0, 0, False
    else:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        gen.set_state(saved["generator"])
        best_state, best, stale = saved["best_state"], float(saved["best"]), int(saved["stale"])
        epochs, stopped = int(saved["epochs"]), bool(saved["stopped"])
    while epochs < cfg.multistep_epochs and not stopped:
        epochs += 1
        order = torch.randperm(len(starts), generator=gen)
        for b in range(0, len(order), cfg.batch_size):
            sel = order[b : b + cfg.batch_size]
            loss = _rollout_loss(model, obs, act, nxt, starts[sel], mask[sel])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
        loss_v = val_loss()
        if loss_v < best or v_starts is None:
            best, stale, best_state = loss_v, 0, copy.deepcopy(model.state_dict())
        else:
            stale += 1
            stopped = stale >= cfg.patience
        ck.save("multistep", logs, gen, model=model.state_dict(), opt=opt.state_dict(), best_state=best_state,
                best=best, stale=stale, epochs=epochs, stopped=stopped)
    model.load_state_dict(best_state)
    return {"epochs": epochs, "val_rollout_loss": best}


@torch.no_grad()
def _set_disagreement_ref(model: EnsembleDynamics, val: Transitions) -> None:
    data = val if len(val) else None
    if data is None:
        return
    d = model.disagreement(_t(data.obs), _t(data.act))
    model.disagreement_ref.copy_(torch.quantile(d, 0.99))


def fit(kind: str, train: Transitions, val: Transitions, seed: int = 0, config: FitConfig | None = None,
        checkpoint: str | Path | None = None, task: str | None = None) -> tuple[DynamicsModel, dict]:
    """Fit a model of ``kind`` on ``train``, selecting by ``val``; returns the model and a training log.

    The model is in eval mode. Normalisation statistics come from ``train`` only. With ``checkpoint`` (a file
    path), the fit's state is written there after every epoch and a fit found there is continued (see the
    module's docstring); the linear model, one least-squares solve, has none. ``sim`` (needs ``task``) learns
    nothing: it takes the data's statistics (the initial observations' mean and spread, the first step's guess)
    and its validation residual, as every model does.

    Raises:
        ArtifactError: ``checkpoint`` holds a file that is not a fit checkpoint, or the fit of another kind,
            seed, config or data size.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown dynamics kind {kind!r}: expected one of {', '.join(KINDS)}")
    _check_data(train, val)
    cfg = config or FitConfig()
    if kind == "sim":
        if task is None:
            raise ValueError("dynamics kind 'sim' steps the task's MuJoCo model: pass task=<the data's task>")
        from osrl_arena.dynamics.sim import SimDynamics

        sim = SimDynamics(task)
        _set_data_statistics(sim, train)
        _set_residual_std(sim, val if len(val) else train)
        return sim.eval(), {"method": "the simulator (nothing fitted)"}
    if kind == "linear":
        return fit_linear(train, val).eval(), {"method": "least squares"}
    gen = torch.Generator().manual_seed(int(seed))
    n, m = train.obs_dim, train.act_dim
    identity = {"kind": kind, "seed": int(seed), "config": cfg.to_dict(), "train": len(train), "val": len(val)}
    ck = _FitCheckpoint(None if checkpoint is None else Path(checkpoint), identity)
    model: MLPDynamics
    if kind == "mlp":
        model = MLPDynamics(n, m, cfg.hidden, 1, gen)
    elif kind == "ensemble":
        model = EnsembleDynamics(n, m, cfg.hidden, cfg.members, gen)
    else:
        model = MultistepDynamics(n, m, cfg.hidden, 1, gen, cfg.horizon)
    _set_data_statistics(model, train)
    log = {"one_step": ck.past("one_step")}
    if log["one_step"] is None:
        log["one_step"] = _fit_one_step(model, train, val, cfg, gen, kind == "ensemble", ck)
    if kind == "multistep":
        # Pre-train on 1-step targets, then fine-tune through rollouts: from random weights, H-step
        # backpropagation through an untrained model is unstable (its rollouts diverge).
        log["multistep"] = _fit_multistep(model, train, val, cfg, gen, ck, {"one_step": log["one_step"]})
    model.eval()
    _set_residual_std(model, val if len(val) else train)
    if isinstance(model, EnsembleDynamics):
        _set_disagreement_ref(model, val if len(val) else train)
    return model, log
