"""Synthetic episode rows, shaped like a tournament's, for tests and for trying the report without one.

The numbers are made up (a damage model loosely after the OSRL paper's Table 1: damage grows with eps and
attack rate, SA-DDPG resists small eps, OSRL's damage does not grow with eps but its compounding error grows
with the attack rate). They are not results and must never be reported as such.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from osrl_arena.leaderboard.metrics import SeedLike

# task: (clean return, eps levels)
_TASKS = {
    "InvertedPendulum-v5": (1000.0, (0.3, 1.5, 5.0)),
    "Reacher-v5": (-4.2, (1.5, 2.5, 7.5)),
}
_DEFENDERS = (("ddpg", "passthrough"), ("sa-ddpg", "passthrough"), ("ddpg", "osrl"))
_ATTACKERS = {"fgsm": 0.6, "mad": 0.9}  # attacker: strength
_RATES = (0.25, 0.5, 0.75, 1.0)


def synthetic_episodes(
    rng: SeedLike = 0,
    n_episodes: int = 3,
    tasks: tuple[str, ...] = tuple(_TASKS),
    attack_rates: tuple[float, ...] = _RATES,
) -> pd.DataFrame:
    """Made-up episode rows with every column of a results store.

    Args:
        rng: seed or Generator.
        n_episodes: episodes per (task, victim, attacker, shield, eps, attack_rate), and per no-attack cell.
        tasks: a subset of ``InvertedPendulum-v5``, ``Reacher-v5``.
        attack_rates: the attack rates, each in (0, 1].

    Returns:
        DataFrame, one row per episode: the no-attack rows have ``attacker "none"``, ``eps 0``,
        ``attack_rate 0``.
    """
    gen = np.random.default_rng(rng)
    rows = []
    for task in tasks:
        clean, eps_levels = _TASKS[task]
        for victim, shield in _DEFENDERS:
            robust = 0.8 if victim == "sa-ddpg" else 0.0
            osrl = shield == "osrl"
            cells = [("none", 0.0, 0.0)] + [(a, e, r) for a in _ATTACKERS for e in eps_levels for r in attack_rates]
            for attacker, eps, rate in cells:
                if attacker == "none":
                    base = 0.02 if osrl else 0.0  # false alarms cost a shield a little
                elif osrl:
                    base = 0.6 * rate**2  # compounding model error, independent of eps
                else:
                    size = min(1.0, eps / eps_levels[1]) * (1 - robust * (eps <= eps_levels[0]))
                    base = _ATTACKERS[attacker] * size * rate
                for ep in range(n_episodes):
                    damage = float(np.clip(base + 0.05 * gen.normal(), 0.0, 1.0)) if base else 0.0
                    ret = clean * (1 - damage) if clean > 0 else clean * (1 + 4 * damage)
                    rows.append(
                        {
                            "task": task,
                            "victim": victim,
                            "attacker": attacker,
                            "shield": shield,
                            "eps": eps,
                            "attack_rate": rate,
                            "schedule": "bernoulli",
                            "episode": ep,
                            "seed": 1000 + ep,
                            "return": ret,
                            "length": 1000 if task != "Reacher-v5" else 50,
                            "attacked_steps": int(rate * (1000 if task != "Reacher-v5" else 50)),
                            "detections": int(osrl) * int(rate * 40),
                        }
                    )
    return pd.DataFrame(rows)
