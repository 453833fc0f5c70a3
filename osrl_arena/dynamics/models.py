"""Transition models f(x_{t-1}, a_{t-1}) -> x^_t (paper Section 3.3), all torch modules.

Every model has a batched ``predict(obs (B, N), act (B, M)) -> (B, N)`` in raw observation units (inputs of
the model's ``dtype``; differentiable unless ``differentiable`` is False: ``sim``), and
``rollout(obs0 (B, N), acts (B, H, M)) -> (B, H, N)`` (open loop, from its own predictions).

====================  ========================================================================================
kind                  model
====================  ========================================================================================
``sim``               the exact model: the task's MuJoCo model stepped from the state the observation gives
                      (:mod:`osrl_arena.dynamics.sim`; float64, not differentiable, nothing learned)
``linear``            x^ = A x + B a + c, closed-form least squares (the paper's "alpha s + beta a" plus a bias)
``mlp``               the paper's two-layer fully connected network (256-256, ReLU) on normalised inputs,
                      predicting the normalised delta x_t - x_{t-1}
``ensemble``          k bootstrapped MLPs; ``predict`` is their mean, ``disagreement`` their spread
``multistep``         the MLP, fine-tuned through H-step open-loop rollouts (against compounding error,
                      which the paper's Section 5 blames for OSRL's losses under high attack rates)
====================  ========================================================================================

Every model carries, as buffers (so they travel in the weights file), the statistics the shields need:
``init_obs_mean`` / ``init_obs_std`` (mean and spread of the data's initial observations: the shield's guess
at the first step and that guess's error scale) and ``residual_std`` (per-feature RMS of the 1-step
validation residual: the error scale of every later step, hence of a calibrated beta).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

KINDS = ("linear", "mlp", "ensemble", "multistep", "sim")
#: The kinds fitted to data (``sim`` is the simulator itself).
LEARNED_KINDS = ("linear", "mlp", "ensemble", "multistep")

_STAT_NAMES = (
    "obs_mean", "obs_std", "act_mean", "act_std", "delta_mean", "delta_std",
    "init_obs_mean", "init_obs_std", "residual_std",
)


class DynamicsModel(nn.Module):
    """Base of the transition models: normalisation statistics as buffers, ``predict`` and ``rollout``."""

    kind: str = ""
    #: The dtype ``predict`` takes (the learned models compute in float32; ``sim`` in float64).
    dtype = torch.float32
    #: Whether each row's prediction is computed alone (no matmul over the batch), so callers need not run
    #: it in fixed-size row blocks (:func:`osrl_arena.rows.blocked`) to keep it batch-invariant.
    rows_independent = False
    #: Whether gradients flow through ``predict`` (white-box attacks through the model need it).
    differentiable = True

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {obs_dim} and {act_dim}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        for name in _STAT_NAMES:
            dim = act_dim if name.startswith("act") else obs_dim
            fill = 1.0 if name.endswith("std") else 0.0
            self.register_buffer(name, torch.full((dim,), fill, dtype=torch.float32))

    def set_statistics(self, **stats: torch.Tensor) -> None:
        """Set any of the statistic buffers (``obs_mean``, ``obs_std``, ...), checking shapes."""
        for name, value in stats.items():
            if name not in _STAT_NAMES:
                raise ValueError(f"unknown statistic {name!r}: expected one of {', '.join(_STAT_NAMES)}")
            buf = getattr(self, name)
            value = torch.as_tensor(value, dtype=torch.float32)
            if value.shape != buf.shape:
                raise ValueError(f"{name} must have shape {tuple(buf.shape)}, got {tuple(value.shape)}")
            buf.copy_(value)

    def config(self) -> dict:
        """What :func:`build_model` needs to rebuild this model (goes into the card)."""
        return {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim}

    def _check(self, obs: torch.Tensor, act: torch.Tensor) -> None:
        if obs.shape[-1] != self.obs_dim or act.shape[-1] != self.act_dim or obs.shape[:-1] != act.shape[:-1]:
            raise ValueError(
                f"{self.kind} model expects obs (B, {self.obs_dim}) and act (B, {self.act_dim}), "
                f"got {tuple(obs.shape)} and {tuple(act.shape)}"
            )

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.predict(obs, act)

    def rollout(self, obs0: torch.Tensor, acts: torch.Tensor) -> torch.Tensor:
        """Open-loop predictions x^_{1..H} from x_0 and a_{0..H-1}: obs0 (B, N), acts (B, H, M) -> (B, H, N)."""
        x, out = obs0, []
        for h in range(acts.shape[1]):
            x = self.predict(x, acts[:, h])
            out.append(x)
        return torch.stack(out, dim=1)


class LinearDynamics(DynamicsModel):
    """x^ = A x + B a + c, fitted in closed form (:func:`osrl_arena.dynamics.training.fit_linear`)."""

    kind = "linear"

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__(obs_dim, act_dim)
        self.A = nn.Parameter(torch.eye(obs_dim))
        self.B = nn.Parameter(torch.zeros(obs_dim, act_dim))
        self.c = nn.Parameter(torch.zeros(obs_dim))

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        self._check(obs, act)
        return obs @ self.A.T + act @ self.B.T + self.c


class MLPDynamics(DynamicsModel):
    """``members`` fully connected networks (ReLU), weights stacked on a leading member axis.

    Each member maps normalised (x, a) to the normalised delta; ``predict`` is the mean over members of the
    raw-unit predictions. With ``members=1`` this is the paper's network. Stacking the members lets one
    batched matmul run the whole ensemble (``torch.baddbmm``) instead of k small calls.
    """

    kind = "mlp"

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), members: int = 1,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(obs_dim, act_dim)
        if members < 1 or not hidden or any(h < 1 for h in hidden):
            raise ValueError(f"members must be >= 1 and hidden sizes >= 1, got members={members}, hidden={hidden}")
        self.hidden, self.members = tuple(int(h) for h in hidden), int(members)
        sizes = (obs_dim + act_dim, *self.hidden, obs_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # torch.nn.Linear's default init (uniform +-1/sqrt(fan_in)), drawn from our generator so that a
            # seed fixes the weights without touching the global RNG.
            bound = 1.0 / math.sqrt(fan_in)
            w = (torch.rand(members, fan_in, fan_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(members, 1, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def config(self) -> dict:
        return {**super().config(), "hidden": list(self.hidden), "members": self.members}

    def normalised_delta(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Each member's output: (B, N), (B, M) -> (members, B, N); or (members, B, .) inputs per member."""
        z = torch.cat([(obs - self.obs_mean) / self.obs_std, (act - self.act_mean) / self.act_std], dim=-1)
        if z.dim() == 2:
            z = z.unsqueeze(0).expand(self.members, -1, -1)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            z = torch.baddbmm(b, z, w)
            if i < len(self.weights) - 1:
                z = torch.relu(z)
        return z

    def member_predictions(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Raw-unit predictions of every member: (members, B, N)."""
        self._check(obs, act)
        return obs + self.delta_mean + self.delta_std * self.normalised_delta(obs, act)

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        preds = self.member_predictions(obs, act)
        return preds[0] if self.members == 1 else preds.mean(dim=0)

    def disagreement(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(B,): the members' spread, sqrt(mean over features of their variance), in delta-std units.

        0 for a single network. Scale-free, so one gate threshold fits every task.
        """
        preds = self.member_predictions(obs, act)
        if self.members == 1:
            return torch.zeros(preds.shape[1], dtype=preds.dtype)
        var = preds.var(dim=0, unbiased=False) / self.delta_std**2
        return var.mean(dim=-1).sqrt()


class EnsembleDynamics(MLPDynamics):
    """k bootstrapped MLPs (default 5). ``disagreement_ref`` is the 99th percentile of the disagreement on
    validation data, a reference for the ensemble gate of :class:`osrl_arena.shields.osrl.OSRLShield`."""

    kind = "ensemble"

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), members: int = 5,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(obs_dim, act_dim, hidden, members, generator)
        if members < 2:
            raise ValueError(f"an ensemble needs members >= 2, got {members}; use kind 'mlp' for one network")
        self.register_buffer("disagreement_ref", torch.tensor(float("nan")))


class MultistepDynamics(MLPDynamics):
    """The MLP trained through ``horizon``-step open-loop rollouts (same network; training differs)."""

    kind = "multistep"

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), members: int = 1,
        generator: torch.Generator | None = None, horizon: int = 10,
    ) -> None:
        super().__init__(obs_dim, act_dim, hidden, members, generator)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon = int(horizon)

    def config(self) -> dict:
        return {**super().config(), "horizon": self.horizon}


def build_model(config: dict, generator: torch.Generator | None = None) -> DynamicsModel:
    """A fresh model from :meth:`DynamicsModel.config` (as stored in a card)."""
    kind = config.get("kind")
    if kind == "sim":
        from osrl_arena.dynamics.sim import build_sim

        return build_sim(config)
    try:
        n, m = int(config["obs_dim"]), int(config["act_dim"])
        if kind == "linear":
            return LinearDynamics(n, m)
        hidden = tuple(config.get("hidden", (256, 256)))
        if kind == "mlp":
            return MLPDynamics(n, m, hidden, int(config.get("members", 1)), generator)
        if kind == "ensemble":
            return EnsembleDynamics(n, m, hidden, int(config.get("members", 5)), generator)
        if kind == "multistep":
            return MultistepDynamics(n, m, hidden, int(config.get("members", 1)), generator, int(config.get("horizon", 10)))
    except (KeyError, TypeError) as err:
        raise ValueError(f"model config {config} lacks or mistypes {err}; expected kind, obs_dim, act_dim, ...") from err
    raise ValueError(f"unknown dynamics kind {kind!r}: expected one of {', '.join(KINDS)}")
