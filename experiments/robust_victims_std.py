"""SA-DDPG against DDPG under 10-step PGD, with eps in units of each feature's clean std (SA-DDPG's units).

    python experiments/robust_victims_std.py --task InvertedPendulum-v5 --victims ddpg-invertedpendulum sa-ddpg-std-invertedpendulum --eps 0.3 0.1

The std is the DDPG victim's (the first named), estimated over 10 clean episodes, so both victims face the
same budget. Prints mean ± std of the return over ``--episodes`` seeded episodes per cell.
"""

from __future__ import annotations

import argparse

import numpy as np

from osrl_arena import NoAttack, Passthrough, UniformNoise
from osrl_arena.attacks import make_attacker
from osrl_arena.env import estimate_obs_std
from osrl_arena.env.batch import play_batch
from osrl_arena.victims import load_victim


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="InvertedPendulum-v5")
    parser.add_argument("--victims", nargs="+", required=True)
    parser.add_argument("--eps", type=float, nargs="+", default=[0.3])
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    victims = {name: load_victim(name) for name in args.victims}
    std = estimate_obs_std(victims[args.victims[0]], args.task, episodes=10, seed=10_000)
    print(f"{args.task}: clean std of {args.victims[0]} = {np.round(std, 4).tolist()}")
    seeds = list(range(args.episodes))
    for eps in args.eps:
        for attacker in ("none", "uniform", "pgd-action", "pgd-critic"):
            cells = []
            for name, victim in victims.items():
                agent = NoAttack() if attacker == "none" else UniformNoise() if attacker == "uniform" else make_attacker(attacker, victim)
                recs = play_batch(agent, Passthrough(), victim, seeds, task=args.task, eps=eps, eps_unit="std", obs_std=std)
                r = np.array([x.return_ for x in recs])
                cells.append(f"{name} {r.mean():8.1f} ± {r.std():6.1f}")
            print(f"eps {eps:g} std, {attacker:10s}: " + " | ".join(cells))


if __name__ == "__main__":
    main()
