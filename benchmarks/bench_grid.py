"""A paper-shaped tournament block against raw Gymnasium stepping of the same number of steps, in one run.

    python benchmarks/bench_grid.py --tasks Hopper-v5 sa_ddpg/Ant-v5 InvertedPendulum-v5 --workers 2

Per task, the block is the ``paper`` preset's (its five defenders: SA_DDPG's released DDPG, SA-DDPG convex
and SGLD bare, DDPG + ``osrl-paper``, DDPG + ``osrl-calibrated``) x FGSM (``fgsm-critic``) x the task's
smallest paper eps (scale units) x attack rates 0/25/50/75/100% x ``--episodes`` episodes, played from a
fresh store with ``osrl-arena``'s runner on ``--workers`` processes. Raw is ``gymnasium.make(task)`` stepped
the same total number of task steps, split over the same number of processes, with a constant zero action
and a reset whenever an episode ends (no agents, no arena: the physics and Gymnasium's own Python). The
ratio tournament / raw is what a tournament step costs in physics steps (the goal on Hopper: <= 2x).

``--profile`` also runs one cell per task (DDPG + passthrough, FGSM 25%) under cProfile in this process and
prints where its time goes, grouped (MuJoCo, Gymnasium's Python, the arena, the attack's repair, torch, the
rest).
"""

from __future__ import annotations

import argparse
import cProfile
import multiprocessing as mp
import os
import pstats
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import tomllib

from osrl_arena.tournament.config import parse
from osrl_arena.tournament.runner import run_tournament
from osrl_arena.tournament.store import Store

SHORT = {"sa_ddpg/Ant-v5": "ant", "sa_ddpg/Reacher-v5": "reacher"}


def victims(task: str) -> tuple[str, str, str]:
    short = SHORT.get(task, task.split("-")[0].lower())
    return (f"zhang2020-ddpg-{short}", f"zhang2020-sa-ddpg-convex-{short}", f"zhang2020-sa-ddpg-sgld-{short}")


def block_toml(task: str, episodes: int) -> str:
    from osrl_arena.env.tasks import get_task

    ddpg, convex, sgld = victims(task)
    eps = get_task(task).small_eps
    return f"""
name = "bench-grid"
episodes = {episodes}
seed = 0

[[block]]
task = "{task}"
defenders = [["{ddpg}", "passthrough"], ["{convex}", "passthrough"], ["{sgld}", "passthrough"],
             ["{ddpg}", "osrl-paper"], ["{ddpg}", "osrl-calibrated"]]
attackers = ["fgsm-critic"]
eps = [{eps}]
eps_unit = "scale"
attack_rates = [0.0, 0.25, 0.5, 0.75, 1.0]
"""


def tournament(task: str, episodes: int, workers: int) -> tuple[int, float]:
    """(task steps, wall seconds) of the block played from a fresh store."""
    t = parse(tomllib.loads(block_toml(task, episodes)), source="bench_grid")
    with tempfile.TemporaryDirectory() as tmp:
        db = str(Path(tmp) / "bench.db")
        start = time.perf_counter()
        run_tournament(t, db, workers=workers, progress=False)
        wall = time.perf_counter() - start
        store = Store(db)
        steps = int(store.conn.execute("SELECT SUM(length) FROM episodes").fetchone()[0])
        store.close()
    return steps, wall


def _raw_worker(args: tuple[str, int]) -> float:
    task, steps = args
    env = gym.make(task)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start


def raw(task: str, steps: int, workers: int) -> float:
    """Wall seconds of ``steps`` raw Gymnasium steps split over ``workers`` processes."""
    parts = [steps // workers + (i < steps % workers) for i in range(workers)]
    ctx = mp.get_context("forkserver")
    with ctx.Pool(workers) as pool:
        start = time.perf_counter()
        pool.map(_raw_worker, [(task, p) for p in parts])
        return time.perf_counter() - start


GROUPS = (
    ("mujoco (mj_step, mj_rnePostConstraint, resets)", ("mujoco",)),
    ("gymnasium python", ("gymnasium",)),
    ("torch", ("torch",)),
    ("attack repair (attacks/common.py repair)", ("_feasible", "_segment_bisection", "repair")),
    ("arena and engine (env/batch.py, env/physics.py, rows.py)", ("osrl_arena/env/", "osrl_arena/rows.py")),
)


def profile(task: str, episodes: int) -> None:
    from osrl_arena.tournament.config import Cell
    from osrl_arena.tournament.runner import play_cell

    ddpg = victims(task)[0]
    from osrl_arena.env.tasks import get_task

    cell = Cell(task, ddpg, "fgsm-critic", "passthrough", get_task(task).small_eps, 0.25, "bernoulli", eps_unit="scale")
    play_cell("profile", cell, [0], [0])  # artifacts loaded and cached
    prof = cProfile.Profile()
    prof.enable()
    rows, wall = play_cell("profile", cell, list(range(episodes)), list(range(episodes)))
    prof.disable()
    steps = sum(r["length"] for r in rows)
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values())
    shares = {g: 0.0 for g, _ in GROUPS}
    rest = 0.0
    for (file, _, name), v in stats.items():
        where = f"{file}:{name}"
        for g, keys in GROUPS:
            if any(k in where for k in keys):
                shares[g] += v[2]
                break
        else:
            rest += v[2]
    print(f"\n{task}: one cell (DDPG + passthrough, FGSM 25%), {episodes} episodes, {steps} steps in {wall:.2f} s "
          f"under cProfile ({steps / wall:.0f} steps/s)")
    for g, s in [*shares.items(), ("everything else (numpy, agents, python)", rest)]:
        print(f"  {s / total:6.1%}  {g}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["Hopper-v5", "sa_ddpg/Ant-v5", "InvertedPendulum-v5"])
    p.add_argument("--episodes", type=int, default=10, help="episodes a cell (default 10)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--profile", action="store_true", help="also profile one cell per task")
    args = p.parse_args()
    os.environ.setdefault("OSRL_ARENA_TORCH_THREADS", "1")
    print(f"{'task':<22} {'cells':>5} {'steps':>8} {'tournament s':>13} {'raw s':>7} {'ratio':>6}")
    for task in args.tasks:
        steps, wall = tournament(task, args.episodes, args.workers)
        raw_s = raw(task, steps, args.workers)
        print(f"{task:<22} {25:>5} {steps:>8} {wall:>13.1f} {raw_s:>7.1f} {wall / raw_s:>5.2f}x", flush=True)
    if args.profile:
        for task in args.tasks:
            profile(task, 16)


if __name__ == "__main__":
    main()
