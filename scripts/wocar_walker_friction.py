"""Does Walker2d-v5's foot friction explain why WocaR-PPO's Walker2d agent scores above the README's v2 figure?

    python scripts/wocar_walker_friction.py [--episodes 50] [--victim liang2022-wocar-ppo-walker2d]

Walker2d-v5 gives both feet friction 1.9; v2-v4 gave the right foot 0.9 (Gymnasium's Walker2d-v5 "Version
History"). This plays the victim's deterministic clean episodes (seeds 0..episodes-1) on Walker2d-v5 as it is
and on Walker2d-v5 with the right foot's friction set back to 0.9 (everything else v5), one plain Gymnasium
env each, and prints the returns. The rest of v2 (mujoco-py and MuJoCo 1.5/2.0, healthy reward on the last
step too) is not reproduced.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def returns(victim, xml: str | None, episodes: int) -> np.ndarray:
    import gymnasium as gym

    env = gym.make("Walker2d-v5", **({"xml_file": xml} if xml else {}))
    out = []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        victim.reset([seed])
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(victim.act(obs[None])[0])
            total += float(reward)
            done = terminated or truncated
        out.append(total)
    env.close()
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    import gymnasium
    import torch

    from osrl_arena.victims import load_victim

    torch.set_num_threads(1)  # one env, 16-row forwards: more threads only contend on a shared machine

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--victim", default="liang2022-wocar-ppo-walker2d")
    args = parser.parse_args(argv)
    victim = load_victim(args.victim)
    asset = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "walker2d_v5.xml"
    text = asset.read_text()
    old = 'friction="1.9" pos="-0.10000000000000001 0 0.10000000000000001" quat="0.70710678118654757 0 -0.70710678118654746 0" name="foot_geom"'
    if text.count(old) != 1:
        print(f"{asset}: the right foot's geom is not where this script expects it", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        v2_feet = Path(tmp) / "walker2d_v2_feet.xml"
        v2_feet.write_text(text.replace(old, old.replace('friction="1.9"', 'friction="0.9"')))
        for label, xml in (("Walker2d-v5 (both feet 1.9)", None), ("Walker2d-v5, right foot 0.9 as in v2", str(v2_feet))):
            r = returns(victim, xml, args.episodes)
            print(f"{label}: {r.mean():.1f} ± {r.std():.1f} over {len(r)} episodes (seeds 0..{len(r) - 1}), "
                  f"median {np.median(r):.1f}, min {r.min():.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
