"""Prediction error of a transition model on held-out episodes: h-step open-loop RMSE.

The h-step error is that of x^_{t+h} rolled out from the true x_t with the recorded actions a_t..a_{t+h-1},
over every start t with h steps left in its episode. h = 1 is the plain 1-step error; h = 10 measures what
the shield faces under a sustained attack, when it rolls forward from its own predictions.
"""

from __future__ import annotations

import numpy as np
import torch

from osrl_arena.dynamics.data import Transitions
from osrl_arena.dynamics.models import DynamicsModel


def _windows(episode: np.ndarray, horizon: int) -> np.ndarray:
    """Start indices t whose episode still holds transitions t..t+horizon-1."""
    size = len(episode)
    starts = np.arange(max(size - horizon + 1, 0))
    return starts[episode[starts] == episode[starts + horizon - 1]] if len(starts) else starts


@torch.no_grad()
def open_loop_errors(model: DynamicsModel, data: Transitions, horizon: int) -> np.ndarray:
    """Errors x^_{t+h} - x_{t+h} at step h = ``horizon`` of every full window: (S, N) float64."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    starts = _windows(data.episode, horizon)
    if len(starts) == 0:
        return np.zeros((0, data.obs_dim))
    idx = starts[:, None] + np.arange(horizon)
    obs = torch.as_tensor(data.obs[starts], dtype=model.dtype)
    acts = torch.as_tensor(data.act[idx], dtype=model.dtype)
    pred = model.rollout(obs, acts)[:, -1].double().numpy()
    return pred - data.next_obs[idx[:, -1]]


def rmse(
    model: DynamicsModel, data: Transitions, horizons: tuple[int, ...] = (1, 10), unit: np.ndarray | None = None
) -> dict:
    """RMSE per feature and overall at each horizon, as a JSON-ready dict keyed ``"h1"``, ``"h10"``, ...

    ``overall`` is over all features in raw units (dominated by the widest features); ``overall_normalised``
    averages the squared error of each feature divided by that feature's variance in ``data`` (scale-free).
    ``windows`` is how many starts had the full horizon (NaN errors when 0). With ``unit`` (a victim card's
    ``obs_scale``: the paper's eps units) also ``in_units``: the RMSE of ``err / unit`` and the mean and 99th
    percentile over predictions of the L-inf error ``max_i |err_i| / unit_i`` (features of unit 0 left out),
    which is what the shield compares with beta = eps/2.
    """
    scale = data.next_obs.std(axis=0) if len(data) else np.ones(data.obs_dim)
    scale = np.where(scale > 0, scale, 1.0)
    out = {}
    for h in horizons:
        err = open_loop_errors(model, data, h)
        if len(err) == 0:
            nan = float("nan")
            out[f"h{h}"] = {"per_feature": [nan] * data.obs_dim, "overall": nan, "overall_normalised": nan, "windows": 0}
            continue
        sq = err**2
        out[f"h{h}"] = {
            "per_feature": np.sqrt(sq.mean(axis=0)).tolist(),
            "overall": float(np.sqrt(sq.mean())),
            "overall_normalised": float(np.sqrt((sq / scale**2).mean())),
            "windows": int(len(err)),
        }
        if unit is not None:
            u = np.asarray(unit, dtype=np.float64)
            scaled = np.abs(err[:, u > 0]) / u[u > 0]
            linf = scaled.max(axis=1)
            out[f"h{h}"]["in_units"] = {
                "rmse": float(np.sqrt((scaled**2).mean())),
                "linf_mean": float(linf.mean()),
                "linf_p99": float(np.quantile(linf, 0.99)),
            }
    return out
