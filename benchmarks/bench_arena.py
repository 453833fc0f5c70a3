"""Raw Gymnasium stepping against the arena (NoAttack, Passthrough, constant victim), in one run.

    python benchmarks/bench_arena.py --task Hopper-v5 --chunk 2000 --pairs 30

Both envs are built and warmed up once, then stepped in alternating chunks, so that drift in the machine's
load hits both alike. Each chunk is timed in CPU time of this process (time a busy neighbour takes from us is
not counted) and in wall time. The ratio reported is the median over the alternating pairs, next to the
ratio of the medians. Target: the arena costs <= 1.3x a raw step.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import osrl_arena
from osrl_arena import ConstantVictim, NoAttack, Passthrough


class RawLoop:
    """The task as Gymnasium makes it (its default wrappers included), stepped with a constant action."""

    def __init__(self, task: str) -> None:
        self.env = gym.make(task)
        self.env.reset(seed=0)
        self.action = (self.env.action_space.low + self.env.action_space.high) / 2

    def run(self, steps: int) -> None:
        env, action = self.env, self.action
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()


class ArenaLoop:
    """The arena's three turns a task step, each agent acting on a batch of one (as tournaments call them)."""

    def __init__(self, task: str) -> None:
        self.env = osrl_arena.env(task=task)
        self.agents = {"attacker": NoAttack(), "shield": Passthrough(), "victim": ConstantVictim()}
        for agent in self.agents.values():
            agent.setup(self.env.spec)
            agent.reset([0])
        self.env.reset(seed=0)

    def run(self, steps: int) -> None:
        env, agents = self.env, self.agents
        done = 0
        while done < steps:
            role = env.agent_selection
            if env.terminations[role] or env.truncations[role]:
                env.reset()
                continue
            env.step(agents[role].act(env.observe(role)[None])[0])
            done += role == "victim"


def timed(loop: RawLoop | ArenaLoop, steps: int) -> tuple[float, float]:
    """(CPU seconds, wall seconds) for ``steps`` task steps."""
    cpu, wall = time.process_time(), time.perf_counter()
    loop.run(steps)
    return time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--chunk", type=int, default=2000, help="task steps per timed chunk")
    parser.add_argument("--pairs", type=int, default=30, help="alternating raw/arena chunks")
    args = parser.parse_args()
    if args.chunk < 100 or args.pairs < 3:
        parser.error(f"need --chunk >= 100 and --pairs >= 3 for a stable median, got {args.chunk} and {args.pairs}")
    raw, arena = RawLoop(args.task), ArenaLoop(args.task)
    raw.run(args.chunk), arena.run(args.chunk)  # warm up
    times = np.array([(timed(raw, args.chunk), timed(arena, args.chunk)) for _ in range(args.pairs)])
    # times[pair, raw|arena, cpu|wall]
    print(f"task {args.task}, {args.pairs} alternating pairs of {args.chunk} task steps")
    print(f"{'steps/s (median)':24s}{'CPU time':>12s}{'wall time':>12s}")
    for k, name in enumerate(("raw Gymnasium", "arena (3 turns/step)")):
        cpu, wall = np.median(args.chunk / times[:, k, 0]), np.median(args.chunk / times[:, k, 1])
        print(f"{name:24s}{cpu:12.0f}{wall:12.0f}")
    for j, clock in enumerate(("CPU", "wall")):
        pair = times[:, 1, j] / times[:, 0, j]
        medians = np.median(times[:, 1, j]) / np.median(times[:, 0, j])
        print(f"arena cost per task step ({clock} time): {np.median(pair):.2f}x raw (median of pairs, "
              f"IQR {np.percentile(pair, 25):.2f}-{np.percentile(pair, 75):.2f}), {medians:.2f}x (ratio of medians)")
    print("target: <= 1.3x")


if __name__ == "__main__":
    main()
