"""Victim training speed: plain SB3 DDPG with its defaults against the settings the shipped victims use.

    python benchmarks/bench_victim_training.py --task Hopper-v5 --steps 2000

Each configuration first fills its replay buffer with ``--warmup`` random steps (not timed), then is timed
over ``--steps`` training steps (one gradient step per env step), in one run, so the ratios compare like
with like on this machine's load. Configurations:

* SB3 defaults: DDPG, net_arch [400, 300], batch 256, torch's default thread count;
* defaults with 1 torch thread;
* ours: [256, 256], batch 256, 1 thread (the shipped DDPG victims);
* ours with batch 100;
* ours with 2 threads;
* SA-DDPG (ours + the PGD smoothness regulariser, 5 steps).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import NormalActionNoise

from osrl_arena.victims.training import SADDPG


def steps_per_s(task: str, steps: int, warmup: int, threads: int | None, cls=DDPG, **kw) -> float:
    torch.set_num_threads(threads or torch.get_num_threads())
    env = gym.make(task)
    n = env.action_space.shape[0]
    model = cls("MlpPolicy", env, learning_starts=warmup, seed=0, device="cpu",
                action_noise=NormalActionNoise(np.zeros(n), 0.1 * np.ones(n)), **kw)
    model.learn(warmup)  # fills the buffer; no updates yet
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=1000)
    args = parser.parse_args()
    default_threads = torch.get_num_threads()
    ours = dict(policy_kwargs=dict(net_arch=[256, 256]), batch_size=256)
    configs = {
        f"SB3 defaults ({default_threads} threads)": (default_threads, DDPG, {}),
        "SB3 defaults, 1 thread": (1, DDPG, {}),
        "ours [256,256] b256, 1 thread": (1, DDPG, ours),
        "ours [256,256] b100, 1 thread": (1, DDPG, {**ours, "batch_size": 100}),
        "ours [256,256] b256, 2 threads": (2, DDPG, ours),
        "SA-DDPG (ours + PGD-5)": (1, SADDPG, {**ours, "sa_eps": 0.075, "total_for_ramp": 1}),
    }
    results = {name: steps_per_s(args.task, args.steps, args.warmup, t, cls, **kw) for name, (t, cls, kw) in configs.items()}
    base = next(iter(results.values()))
    print(f"{args.task}: training steps/s after a {args.warmup}-step warm-up, {args.steps} timed steps")
    for name, rate in results.items():
        print(f"{name:36s}{rate:8.1f} steps/s {rate / base:6.2f}x")


if __name__ == "__main__":
    main()
