"""Leaderboard: pure metrics, rankings, the zero-sum game, ratings, tables and the report.

``metrics`` holds the pure functions; ``tables`` builds and renders the leaderboard as text; ``report``
writes Markdown + one self-contained HTML page (it imports matplotlib and Altair, so it is not imported here);
``io.load_episodes`` is the one place that reads the results store.
"""

from osrl_arena.leaderboard.io import load_episodes
from osrl_arena.leaderboard.metrics import (
    attacker_damage,
    frontier,
    interval_estimates,
    matrix,
    normalised_returns,
    openskill_ratings,
    solve_zero_sum,
    worst_case,
)
from osrl_arena.leaderboard.tables import build_leaderboard, leaderboard_text

__all__ = [
    "attacker_damage",
    "build_leaderboard",
    "frontier",
    "interval_estimates",
    "leaderboard_text",
    "load_episodes",
    "matrix",
    "normalised_returns",
    "openskill_ratings",
    "solve_zero_sum",
    "worst_case",
]
