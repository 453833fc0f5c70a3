"""Does a shipped victim survive fine-tuning? Load its weights into a fresh SB3 model and train on.

    python experiments/probe_finetune.py --algo td3 --init-from td3-hopper --lr 1e-4 --warmup policy

The fresh model has an empty replay buffer and fresh Adam moments (shipped zips carry neither). The first
``--learning-starts`` steps fill the buffer, with uniform random actions (SB3's default, ``--warmup
random``) or with the loaded policy plus the training noise (``--warmup policy``); ``--buffer`` loads a
saved replay buffer instead. Prints the deterministic return of 3 seeded episodes after every
``--every`` steps.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from osrl_arena.checkpoints import load_replay
from osrl_arena.victims.training import VictimTrainConfig, _init_weights, _make_model, evaluate_policy_returns


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="ddpg")
    parser.add_argument("--init-from", required=True, help="a shipped victim")
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--warmup", choices=("random", "policy"), default="random")
    parser.add_argument("--buffer", help="a replay buffer saved by a train-victim checkpoint "
                        "(RUN/checkpoint/replay-STEPS.npz; read with allow_pickle=False)")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--every", type=int, default=2000)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    cfg = VictimTrainConfig(task=args.task, algo=args.algo, timesteps=args.steps, learning_rate=args.lr,
                            learning_starts=args.learning_starts, init_from=args.init_from)
    size = None
    if args.buffer:
        with np.load(args.buffer, allow_pickle=False) as z:
            size = int(z["buffer_size"])  # the run's buffer, which load_replay fills as it was
    model = _make_model(cfg, gym.make(args.task), None, buffer_size=size)
    _init_weights(model, cfg)
    if args.warmup == "policy":
        sample = OffPolicyAlgorithm._sample_action
        # Act with the loaded policy (plus noise) while the buffer fills: learning_starts=0 for acting only.
        model._sample_action = lambda ls, noise=None, n=1: sample(model, 0, noise, n)  # type: ignore[method-assign]
    if args.buffer:
        load_replay(model.replay_buffer, Path(args.buffer), "pass RUN/checkpoint/replay-STEPS.npz of a train-victim run")
        model.learning_starts = 0
    print(f"{args.algo} from {args.init_from}, lr {args.lr}, warmup {args.warmup}, buffer {args.buffer or 'empty'}")
    print(f"  0 steps: {evaluate_policy_returns(model, args.task, 3, 10_000).round(0)}", flush=True)
    while model.num_timesteps < args.steps:
        t = time.time()
        model.learn(args.every, reset_num_timesteps=False)
        returns = evaluate_policy_returns(model, args.task, 3, 10_000).round(0)
        print(f"  {model.num_timesteps} steps: {returns} ({time.time() - t:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
