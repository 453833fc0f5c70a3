"""A tournament plays the cells that differ only in attack rate as one lockstep batch (runner.play_cells); every
row must be what its cell played alone gives, bit for bit, whatever the schedule, shield or attacker."""

from __future__ import annotations

import pytest

from osrl_arena.env.arena import ArenaEnv
from osrl_arena.env.batch import play_batch
from osrl_arena.tournament.config import Cell
from osrl_arena.tournament.runner import build_agents, group_jobs, play_cells

TASK, VICTIM = "InvertedPendulum-v5", "zhang2020-ddpg-invertedpendulum"
SEEDS = [0, 3, 16, 17, 40]
FIELDS = ("seed", "return", "length", "attacked_steps", "detections", "detected_attacked", "terminated")


def _cells(attacker: str, shield: str, schedule: str) -> list[Cell]:
    return [Cell(TASK, VICTIM, attacker, shield, 0.3, rate, schedule, max_episode_steps=80, eps_unit="scale")
            for rate in (0.0, 0.25, 0.6, 1.0)]


def _rows(rows):
    return [tuple(r[k] for k in FIELDS) for r in rows]


@pytest.mark.parametrize("schedule", ["bernoulli", "burst", "budget"])
@pytest.mark.parametrize("attacker, shield", [("fgsm-critic", "osrl-paper"), ("mix(uniform:0.5,fgsm-critic:0.5)", "osrl-drift-projected")])
def test_a_group_gives_each_cell_the_rows_it_gives_alone(schedule, attacker, shield):
    cells = _cells(attacker, shield, schedule)
    episodes = list(range(len(SEEDS)))
    together = play_cells("t", [(c, episodes, SEEDS) for c in cells])
    for cell, (rows, wall) in zip(cells, together):
        ((alone, _),) = play_cells("t", [(cell, episodes, SEEDS)])
        assert _rows(rows) == _rows(alone), cell.key
        assert {r["attack_rate"] for r in rows} == {cell.attack_rate} and wall > 0
    attacked = [sum(r["attacked_steps"] for r in rows) for rows, _ in together]
    assert attacked[0] == 0 < attacked[1] < attacked[3]  # the rates differ inside the batch


def test_a_timed_attack_reading_the_arena_rate_plays_its_cells_one_by_one():
    cells = _cells("timed-value", "passthrough", "bernoulli")[1:]  # its target rate must be > 0
    episodes = list(range(3))
    together = play_cells("t", [(c, episodes, SEEDS[:3]) for c in cells])
    for cell, (rows, _) in zip(cells, together):
        assert _rows(rows) == _rows(play_cells("t", [(cell, episodes, SEEDS[:3])])[0][0])
    # play_batch itself refuses arenas of several rates for such an attacker.
    arenas = [ArenaEnv(task=TASK, eps=0.05, attack_rate=rate, max_episode_steps=10) for rate in (0.25, 0.5)]
    cell = Cell(TASK, VICTIM, "timed-value", "passthrough", 0.05, 0.25, "bernoulli", max_episode_steps=10)
    attacker, shield, victim, _ = build_agents(cell, arenas[0].spec)
    assert attacker.reads_attack_rate
    with pytest.raises(ValueError, match="reads spec.attack_rate"):
        play_batch(attacker, shield, victim, [0, 1], arenas=arenas)


def test_play_batch_refuses_arenas_of_another_game_and_groups_keep_the_config_order():
    a = ArenaEnv(task=TASK, eps=0.05, max_episode_steps=10)
    b = ArenaEnv(task=TASK, eps=0.06, max_episode_steps=10)
    cell = Cell(TASK, VICTIM, "uniform", "passthrough", 0.05, 1.0, "bernoulli", max_episode_steps=10)
    attacker, shield, victim, _ = build_agents(cell, a.spec)
    with pytest.raises(ValueError, match="share one spec up to the attack rate"):
        play_batch(attacker, shield, victim, [0, 1], arenas=[a, b])
    c1, c2 = _cells("fgsm-critic", "passthrough", "bernoulli")[:2]
    d1 = Cell(TASK, VICTIM, "uniform", "passthrough", 0.3, 0.0, "bernoulli", max_episode_steps=80, eps_unit="scale")
    jobs = [("t", c1, [0], [0]), ("t", d1, [0], [0]), ("t", c2, [0], [0]), ("u", c1, [0], [0])]
    assert group_jobs(jobs) == [[jobs[0], jobs[2]], [jobs[1]], [jobs[3]]]
    with pytest.raises(ValueError, match="differ only in attack rate"):
        play_cells("t", [(c1, [0], [0]), (d1, [0], [0])])
