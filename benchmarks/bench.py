"""Tournament speed on one core: raw stepping, a naive loop, the AEC path and the batched engine.

    python benchmarks/bench.py --task Hopper-v5 --envs 64 --steps 4000

All four play the same match — FGSM (critic objective) + an OSRL shield with the paper's MLP (256-256)
+ a TD3-sized victim ([400, 300] actor and critic, random weights) — and report env steps per second:

* raw:     Gymnasium stepping with a constant action (the limit: no agents at all);
* naive:   one env, a per-step Python loop calling torch on a batch of one for each agent, no arena;
* AEC:     ``osrl_arena.play_episode`` through the PettingZoo AEC env, one env;
* batched: ``osrl_arena.env.batch.play_batch``, ``--envs`` envs in lockstep, one agent call per role;
* batched, plain forwards: the same with every network called on the whole batch at once instead of
  :func:`osrl_arena.rows.blocked`'s 16-row blocks (not batch-invariant: shows what the invariance costs).

Episodes are fixed-length (``terminate_when_unhealthy=False``), so resets do not dominate. Each figure is the
best of ``--repeats`` timings, taken in turns, so a noisy machine slows every method alike. Targets on
Hopper-v5: batched >= 0.5x raw and >= 5x naive.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from osrl_arena import play_episode
from osrl_arena.attacks import make_attacker
from osrl_arena.dynamics.models import MLPDynamics
from osrl_arena.env.arena import ArenaEnv
from osrl_arena.shields.osrl import OSRLShield
from osrl_arena.env.batch import play_batch
from osrl_arena import rows
from osrl_arena.victims import load_victim


def make_victim(task: str, folder: Path):
    from stable_baselines3 import TD3

    env = gym.make(task)
    model = TD3("MlpPolicy", env, policy_kwargs=dict(net_arch=[400, 300]), seed=0, device="cpu")
    path = folder / "td3-sized.zip"
    model.save(path)
    return load_victim(path, task=task, algo="td3")


def raw(task: str, steps: int, task_kwargs: dict) -> float:
    env = gym.make(task, **task_kwargs)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def naive(task: str, steps: int, task_kwargs: dict, victim, dyn: MLPDynamics, eps: float) -> float:
    """What one would write without the arena: per step, FGSM, shield and victim on a batch of one."""
    env = gym.make(task, **task_kwargs)
    x, _ = env.reset(seed=0)
    prev_x, prev_a = None, None
    beta = eps / 2
    start = time.perf_counter()
    for _ in range(steps):
        xt = torch.as_tensor(x, dtype=torch.float32)[None]
        delta = torch.zeros_like(xt, requires_grad=True)
        q = victim.critic(xt, victim.actor(xt + delta)).sum()
        (grad,) = torch.autograd.grad(q, delta)
        x_tilde = xt - eps * grad.sign()
        with torch.no_grad():
            if prev_x is not None:
                x_hat = dyn.predict(prev_x, prev_a)
                if (x_tilde - x_hat).abs().max() > beta:
                    x_tilde = x_hat
            action = victim.actor(x_tilde)
        prev_x, prev_a = x_tilde, action
        x, _, terminated, truncated, _ = env.step(action[0].numpy().astype(np.float64))
        if terminated or truncated:
            x, _ = env.reset()
            prev_x = None
    return steps / (time.perf_counter() - start)


def agents(victim, dyn, eps):
    return make_attacker("fgsm-critic", victim), OSRLShield(dyn, beta="eps/2", first_step="passthrough")


def aec(task: str, steps: int, task_kwargs: dict, victim, dyn, eps: float, T: int) -> float:
    arena = ArenaEnv(task=task, eps=eps, max_episode_steps=T, task_kwargs=task_kwargs)
    attacker, shield = agents(victim, dyn, eps)
    done, seed = 0, 0
    start = time.perf_counter()
    while done < steps:
        done += play_episode(attacker, shield, victim, seed=seed, env=arena).length
        seed += 1
    return done / (time.perf_counter() - start)


def batched(task: str, steps: int, task_kwargs: dict, victim, dyn, eps: float, T: int, n_envs: int) -> float:
    arenas = [ArenaEnv(task=task, eps=eps, max_episode_steps=T, task_kwargs=task_kwargs) for _ in range(n_envs)]
    for env in arenas[1:]:
        env.spec = arenas[0].spec
    attacker, shield = agents(victim, dyn, eps)
    done, seed = 0, 0
    start = time.perf_counter()
    while done < steps:
        recs = play_batch(attacker, shield, victim, list(range(seed, seed + n_envs)), arenas=arenas)
        done += sum(r.length for r in recs)
        seed += n_envs
    return done / (time.perf_counter() - start)


@contextlib.contextmanager
def plain_forwards():
    """Every osrl_arena module's ``blocked`` swapped for a plain call on the whole batch (timing only)."""

    def plain(fn, *xs, row_ids=None):
        return fn(*xs)

    mods = [m for name, m in list(sys.modules.items()) if name.startswith("osrl_arena") and getattr(m, "blocked", None) is rows.blocked]
    for m in mods:
        m.blocked = plain
    try:
        yield
    finally:
        for m in mods:
            m.blocked = rows.blocked


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper-v5")
    parser.add_argument("--envs", type=int, default=64, help="envs in lockstep for the batched engine")
    parser.add_argument("--steps", type=int, default=4000, help="env steps per timing (batched: x envs/16)")
    parser.add_argument("--eps", type=float, default=1.0)
    parser.add_argument("--episode-steps", type=int, default=200, help="fixed episode length")
    parser.add_argument("--repeats", type=int, default=3, help="timings per method, taken in turns; the best counts")
    args = parser.parse_args()
    torch.set_num_threads(1)
    task_kwargs = {"terminate_when_unhealthy": False} if args.task in ("Hopper-v5", "Walker2d-v5", "Ant-v5") else {}
    with tempfile.TemporaryDirectory() as tmp:
        victim = make_victim(args.task, Path(tmp))
    n, m = victim.obs_dim, victim.act_dim
    dyn = MLPDynamics(n, m, hidden=(256, 256), generator=torch.Generator().manual_seed(0)).eval()
    T = args.episode_steps
    batched_steps = max(args.steps * 4, args.envs * T)

    def batched_plain() -> float:
        with plain_forwards():
            return batched(args.task, batched_steps, task_kwargs, victim, dyn, args.eps, T, args.envs)

    methods = {
        "raw Gymnasium": lambda: raw(args.task, args.steps * 4, task_kwargs),
        "naive loop (1 env)": lambda: naive(args.task, args.steps, task_kwargs, victim, dyn, args.eps),
        "AEC play_episode (1 env)": lambda: aec(args.task, args.steps, task_kwargs, victim, dyn, args.eps, T),
        f"batched engine ({args.envs} envs)": lambda: batched(
            args.task, batched_steps, task_kwargs, victim, dyn, args.eps, T, args.envs
        ),
        "  same, plain forwards": batched_plain,
    }
    results = {name: 0.0 for name in methods}
    for _ in range(max(1, args.repeats)):
        for name, run in methods.items():
            results[name] = max(results[name], run())
    raw_rate = results["raw Gymnasium"]
    naive_rate = results["naive loop (1 env)"]
    print(f"{args.task}: FGSM-critic + OSRL MLP shield (256-256) + TD3-sized victim (400-300), 1 thread, "
          f"episodes of {T} steps")
    print(f"{'':32s}{'steps/s':>10s}{'x raw':>9s}{'x naive':>9s}")
    for name, rate in results.items():
        print(f"{name:32s}{rate:10.0f}{rate / raw_rate:9.2f}{rate / naive_rate:9.2f}")
    b, plain = list(results.values())[-2:]
    print(f"16-row blocks (batch invariance on any BLAS) cost: batched engine at {b / plain:.2f}x its speed with plain forwards")
    print(f"targets: batched >= 0.5x raw ({'met' if b >= 0.5 * raw_rate else 'NOT met'}), "
          f">= 5x naive ({'met' if b >= 5 * naive_rate else 'NOT met'})")


if __name__ == "__main__":
    main()
