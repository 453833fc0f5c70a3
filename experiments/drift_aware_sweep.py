"""Probe (issue 14): the drift-aware attacker's shrink (and objective) against osrl-drift and osrl-drift-projected,
a few batched episodes (seeds 0..n-1) at the coordinates of experiments/drift_aware.toml. Log:
runs/logs/drift_aware_sweep.txt.

    python experiments/drift_aware_sweep.py TASK VICTIM EPS EPISODES SHRINKS OBJECTIVE
    python experiments/drift_aware_sweep.py Hopper-v5 zhang2020-ddpg-hopper 0.075 8 1,0.5,0.25 action
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    parser = argparse.ArgumentParser(description="drift-aware's shrink against osrl-drift and osrl-drift-projected")
    parser.add_argument("task")
    parser.add_argument("victim")
    parser.add_argument("eps", type=float, help="eps in the victim's scale units")
    parser.add_argument("episodes", type=int)
    parser.add_argument("shrinks", help="comma-separated, e.g. 1,0.5,0.25")
    parser.add_argument("objective", choices=["action", "critic"])
    args = parser.parse_args()

    import numpy as np
    import torch

    from osrl_arena.attacks.drift_aware import DriftAware
    from osrl_arena.env import ArenaEnv
    from osrl_arena.env.batch import play_batch
    from osrl_arena.shields.presets import make_shield
    from osrl_arena.victims import load_victim

    torch.set_num_threads(1)
    victim = load_victim(args.victim)
    n = args.episodes
    for preset in ("osrl-drift", "osrl-drift-projected"):
        for rho in [float(r) for r in args.shrinks.split(",")]:
            t = time.time()
            arenas = [ArenaEnv(task=args.task, eps=args.eps, eps_unit="scale", obs_scale=victim.card["obs_scale"]) for _ in range(n)]
            spec = arenas[0].spec
            for env in arenas[1:]:
                env.spec = spec
            victim.setup(spec)
            shield = make_shield(preset, args.victim)
            attacker = DriftAware(victim, shield, objective=args.objective, shrink=rho)
            shield.setup(spec)
            attacker.setup(spec)
            recs = play_batch(attacker, shield, victim, list(range(n)), arenas=arenas)
            R = np.array([r.return_ for r in recs])
            alarm = sum(r.detected_attacked for r in recs) / max(1, sum(r.attacked_steps for r in recs))
            print(args.task, preset, args.objective, rho, "mean", round(R.mean(), 1), "alarm", round(alarm, 3),
                  "len", np.mean([r.length for r in recs]), round(time.time() - t, 1), "s", flush=True)


if __name__ == "__main__":
    main()
