"""Raw Gymnasium stepping against the arena (NoAttack, Passthrough, constant victim), in one run.

    python scripts/bench_arena.py --task Hopper-v5 --steps 20000 --repeats 7

Raw and arena runs alternate, so that drift in the machine's load hits both; the ratio reported is the
median over the alternating pairs (and the ratio of the medians). Target: the arena costs <= 1.3x a raw step.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import osrl_arena
from osrl_arena import ConstantVictim, NoAttack, Passthrough


def raw_steps_per_s(task: str, steps: int) -> float:
    env = gym.make(task)
    env.reset(seed=0)
    action = (env.action_space.low + env.action_space.high) / 2
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def arena_steps_per_s(task: str, steps: int) -> float:
    arena = osrl_arena.env(task=task)
    agents = {"attacker": NoAttack(), "shield": Passthrough(), "victim": ConstantVictim()}
    for role, agent in agents.items():
        agent.setup(arena.spec)
        agent.reset([0])
    arena.reset(seed=0)
    done_steps = 0
    start = time.perf_counter()
    while done_steps < steps:
        role = arena.agent_selection
        if arena.terminations[role] or arena.truncations[role]:
            arena.reset()
            continue
        arena.step(agents[role].act(arena.observe(role)[None])[0])
        done_steps += role == "victim"
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=20_000, help="task steps per timing")
    parser.add_argument("--repeats", type=int, default=7, help="alternating raw/arena pairs")
    args = parser.parse_args()
    raw_steps_per_s(args.task, 1000), arena_steps_per_s(args.task, 1000)  # warm up
    raws, arenas = [], []
    for _ in range(args.repeats):
        raws.append(raw_steps_per_s(args.task, args.steps))
        arenas.append(arena_steps_per_s(args.task, args.steps))
    raws, arenas = np.array(raws), np.array(arenas)
    print(f"task {args.task}, {args.steps} steps x {args.repeats} alternating pairs")
    print(f"{'':24s}{'median steps/s':>16s}{'min':>10s}{'max':>10s}")
    print(f"{'raw Gymnasium':24s}{np.median(raws):16.0f}{raws.min():10.0f}{raws.max():10.0f}")
    print(f"{'arena (3 turns/step)':24s}{np.median(arenas):16.0f}{arenas.min():10.0f}{arenas.max():10.0f}")
    pair = raws / arenas
    print(f"arena cost per task step: {np.median(raws) / np.median(arenas):.2f}x raw (ratio of medians), "
          f"{np.median(pair):.2f}x (median of pairs, range {pair.min():.2f}-{pair.max():.2f}); target <= 1.3x")


if __name__ == "__main__":
    main()
