"""A mixed defence: each episode is shielded by one of several shields, drawn by weight.

A zero-sum game's equilibrium is a *mixture* of defences, and a best response to it (the next attacker of a
PSRO loop) must be trained against the mixture, not against one of its members::

    shield = make_shield("mix(osrl-paper-v2:0.7,passthrough:0.3)", "zhang2020-ddpg-invertedpendulum")

Episode ``e`` (its shield seed ``s``) plays member ``j`` with probability ``weights[j]``, drawn from
``np.random.default_rng([s, MIX_STREAM])``: the same seed always gives the same member, whatever the other
rows of the batch are. Every member acts on the whole batch (each keeps its per-row state and RNG for every
row) and the mixture returns, row by row, the output of the row's own member. A row therefore plays exactly
as its member would play it alone; the price is that every member computes every row.
"""

from __future__ import annotations

import re
from typing import Any, Sequence

import numpy as np

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.errors import ConfigError

#: Second word of each row's member-draw RNG seed (keeps the draw apart from the members' own RNGs).
MIX_STREAM = 0x4D1C
_SPEC = re.compile(r"^mix\((.*)\)$")


def parse_mixture(spec: str) -> list[tuple[str, float]]:
    """``"mix(a:0.7,b:0.3)"`` -> ``[("a", 0.7), ("b", 0.3)]``; weights positive and finite, names distinct.

    The weights need not sum to 1: they are normalised.
    """
    m = _SPEC.match(spec.strip())
    hint = 'write it as "mix(PRESET:WEIGHT,PRESET:WEIGHT,...)", e.g. "mix(osrl-paper-v2:0.7,passthrough:0.3)"'
    if not m or not m.group(1).strip():
        raise ConfigError(f"shield mixture {spec!r}: {hint}")
    out: list[tuple[str, float]] = []
    for part in m.group(1).split(","):
        name, sep, weight = part.strip().rpartition(":")
        try:
            w = float(weight)
        except ValueError:
            w = float("nan")
        if not sep or not name or not np.isfinite(w) or w <= 0:
            raise ConfigError(f"shield mixture {spec!r}: member {part.strip()!r} needs a positive weight; {hint}")
        if name.startswith("mix("):
            raise ConfigError(f"shield mixture {spec!r}: a member cannot be a mixture itself")
        out.append((name, w))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"shield mixture {spec!r}: a member appears twice; add up its weights instead")
    return out


def mixture_spec(weights: dict[str, float], digits: int = 6) -> str:
    """The ``mix(...)`` string of ``{preset: weight}`` (members of weight 0 left out), weights rounded."""
    parts = [f"{name}:{round(float(w), digits):g}" for name, w in weights.items() if round(float(w), digits) > 0]
    if not parts:
        raise ConfigError(f"a shield mixture needs a member of positive weight, got {weights}")
    return "mix(" + ",".join(parts) + ")"


class MixtureShield(BaseAgent):
    """Each episode shielded by one member, drawn with probability ``weights`` from its shield seed."""

    role = "shield"

    def __init__(self, shields: Sequence[Any], weights: Sequence[float], name: str = "") -> None:
        super().__init__()
        w = np.asarray(weights, dtype=np.float64)
        if len(shields) == 0 or w.shape != (len(shields),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ConfigError(
                f"MixtureShield needs one non-negative weight per shield with a positive sum, got {len(shields)} "
                f"shields and weights {list(weights)}"
            )
        self.shields = list(shields)
        self.weights = w / w.sum()
        self.name = name or mixture_spec({getattr(s, "name", str(i)): x for i, (s, x) in enumerate(zip(shields, self.weights))})
        self.members = np.zeros(0, dtype=np.int64)  # the member of each row, set by reset
        self._observers = [s for s in self.shields if type(s).observe is not BaseAgent.observe]

    def setup(self, spec: ArenaSpec) -> None:
        super().setup(spec)
        for s in self.shields:
            s.setup(spec)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        rows = [int(seeds)] if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
        cdf = np.cumsum(self.weights)
        draws = [np.random.default_rng([s & (2**63 - 1), MIX_STREAM]).random() for s in rows]
        self.members = np.minimum(np.searchsorted(cdf, draws, side="right"), len(self.shields) - 1)
        for s in self.shields:
            s.reset(seeds)

    def observe(self, info: dict[str, Any]) -> None:
        for s in self._observers:
            s.observe(info)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if len(self.members) != obs.shape[0]:
            raise RuntimeError(
                f"MixtureShield was reset for {len(self.members)} rows but got a batch of {obs.shape[0]}; "
                "call reset(seeds) with one seed per row"
            )
        outs = [np.asarray(s.act(obs), dtype=np.float64) for s in self.shields]
        out = outs[0].copy()
        for j in range(1, len(outs)):
            rows = self.members == j
            out[rows] = outs[j][rows]
        return out
