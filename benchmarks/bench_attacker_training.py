"""PPO training steps/s on the bare task against PPO in a role view (attacker or shield), side by side, in one run.

    python benchmarks/bench_attacker_training.py --tasks InvertedPendulum-v5 Hopper-v5 --steps 8192 --repeats 2

Both sides train SB3 PPO with the same hyperparameters (``RoleTrainConfig``'s defaults, ``n_steps``
scaled so each timing holds whole rollouts), the same ``--n-envs`` and the same vec env (``--vec-env``). The
role view adds, per task step, the victim's forward pass (an SB3 MLP on a batch padded to 16 rows), the
shield's turn and the arena's bookkeeping. The victim is the task's shipped one (``ddpg-invertedpendulum``,
``ddpg-hopper``) where it is in ``policies/``; otherwise an untrained DDPG of the same architecture
(256-256, so the same cost per step), shipped to a temporary folder, stands in, and the table says so.

``--victim``, ``--shield``, ``--eps-unit`` and ``--methods`` time another match: e.g. a PA-AD director
(``paad``: the role view's action is a direction, turned into the perturbation by a ``--paad-steps`` PGD actor)
against a drift shield, beside SA-RL (``rl``) and bare PPO::

    python benchmarks/bench_attacker_training.py --tasks Hopper-v5 --victim zhang2020-ddpg-hopper \
        --shield osrl-drift-projected --eps 0.075 --eps-unit scale --methods rl paad --paad-steps 3 --steps 4096

``shield`` times a learned shield's training instead (the shield role view, against ``--attacker``, a pool
``mix(...)`` or one attacker; ``--shield`` is then unused)::

    python benchmarks/bench_attacker_training.py --tasks Hopper-v5 --victim zhang2020-ddpg-hopper --eps 0.075 \
        --eps-unit scale --methods shield --attacker "mix(none:0.25,uniform:0.25,fgsm-critic:0.5)" --steps 4096

``--rows N`` also times each method in the batched role view (``RoleTrainConfig(rows=N)``: N episodes in
lockstep in one process, the fixed agents acting once per turn for all of them), beside the one-episode views
of ``--n-envs`` processes; the rollout holds the same number of steps on both sides::

    python benchmarks/bench_attacker_training.py --tasks Hopper-v5 --victim zhang2020-ddpg-hopper --eps 0.075 \
        --eps-unit scale --methods shield --attacker sa-critic --rows 16 --steps 4096

Bare and role timings alternate, so drift in the machine's load hits both; each figure is the median over
``--repeats``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import torch

from osrl_arena.attacks.training import RoleTrainConfig, make_vec_env
from osrl_arena.victims.sb3 import policies_dir, ship_victim

SHIPPED = {"InvertedPendulum-v5": "ddpg-invertedpendulum", "Hopper-v5": "ddpg-hopper"}


def _victim_for(task: str, tmp: Path) -> tuple[str, str]:
    """``(victim source, description)``: the shipped victim, else an untrained 256-256 DDPG stand-in."""
    name = SHIPPED.get(task)
    if name and (policies_dir() / f"{name}.zip").exists():
        return name, name
    from stable_baselines3 import DDPG

    model = DDPG("MlpPolicy", gym.make(task), policy_kwargs=dict(net_arch=[256, 256]), seed=0, device="cpu")
    model.save(tmp / "standin.zip")
    stem = f"standin-{task.lower()}"
    ship_victim(tmp / "standin.zip", stem, task, "ddpg", "untrained stand-in", {}, 0, 0, 0.0, episodes=1,
                policies=tmp, verify_with_sb3=False)
    return str(tmp / f"{stem}.zip"), f"untrained 256-256 DDPG stand-in ({name or 'no victim'} not shipped)"


def _bare_vec_env(task: str, n_envs: int, vec_env: str):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [lambda: Monitor(gym.make(task)) for _ in range(n_envs)]
    return SubprocVecEnv(fns) if vec_env == "subproc" else DummyVecEnv(fns)


def steps_per_s(cfg: RoleTrainConfig, steps: int, role: bool) -> float:
    """Environment steps per second of ``model.learn(steps)`` (collection and updates), env made outside."""
    from stable_baselines3 import PPO

    venv = make_vec_env(cfg) if role else _bare_vec_env(str(cfg.task), cfg.n_envs, cfg.vec_env)
    try:
        model = PPO(
            "MlpPolicy", venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
            policy_kwargs=dict(net_arch=list(cfg.net_arch)), seed=cfg.seed, verbose=0, device="cpu",
        )
        start = time.perf_counter()
        model.learn(steps)
        return model.num_timesteps / (time.perf_counter() - start)
    finally:
        venv.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["InvertedPendulum-v5", "Hopper-v5"])
    parser.add_argument("--steps", type=int, default=8192, help="environment steps per timing (whole rollouts)")
    parser.add_argument("--repeats", type=int, default=2, help="alternating bare/role pairs per task")
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--vec-env", choices=("subproc", "dummy"), default="subproc")
    parser.add_argument("--eps", type=float, default=None, help="attack eps (default: each task's middle paper eps)")
    parser.add_argument("--eps-unit", choices=("raw", "scale"), default="raw")
    parser.add_argument("--victim", help="the victim (default: each task's shipped DDPG, or a stand-in)")
    parser.add_argument("--shield", default="passthrough", help="the fixed shield preset")
    parser.add_argument("--methods", nargs="+", choices=("rl", "paad", "shield"), default=["rl"],
                        help="what PPO learns: an attacker (rl: SA-RL, paad: a PA-AD director) or a shield")
    parser.add_argument("--attacker", default="uniform", help="the fixed attacker (or pool) of the shield method")
    parser.add_argument("--paad-steps", type=int, default=10, help="PGD steps of PA-AD's actor")
    parser.add_argument("--rows", type=int, default=0, help="also time the batched role view with this many rows")
    args = parser.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            victim, about = (args.victim, args.victim) if args.victim else _victim_for(task, Path(tmp))
            n_steps = max(64, args.steps // (2 * args.n_envs))  # two rollouts per timing
            from osrl_arena.attacks.training import resolve_config

            common = dict(victim=victim, task=task, eps=args.eps, eps_unit=args.eps_unit, paad_steps=args.paad_steps,
                          n_envs=args.n_envs, vec_env=args.vec_env, n_steps=n_steps, batch_size=min(256, n_steps * args.n_envs))
            cfgs = {m: resolve_config(RoleTrainConfig(**common, role="shield", attacker=args.attacker) if m == "shield"
                                      else RoleTrainConfig(**common, shield=args.shield, method=m)) for m in args.methods}
            batched = {}
            if args.rows:
                b_steps = max(8, args.steps // (2 * args.rows))
                batched = {m: dataclasses.replace(cfg, n_envs=1, rows=args.rows, n_steps=b_steps,
                                                  batch_size=min(256, b_steps * args.rows)) for m, cfg in cfgs.items()}
            bare: list[float] = []
            role: dict[str, list[float]] = {m: [] for m in cfgs}
            role_b: dict[str, list[float]] = {m: [] for m in batched}
            for _ in range(args.repeats):
                bare.append(steps_per_s(cfgs[args.methods[0]], args.steps, role=False))
                for m, cfg in cfgs.items():
                    role[m].append(steps_per_s(cfg, args.steps, role=True))
                    if m in batched:
                        role_b[m].append(steps_per_s(batched[m], args.steps, role=True))
            b = statistics.median(bare)
            for m, cfg in cfgs.items():
                r = statistics.median(role[m])
                rb = statistics.median(role_b[m]) if m in role_b else float("nan")
                against = f"attacker {cfg.attacker}" if cfg.role == "shield" else f"shield {cfg.shield}"
                rows.append((task, m, b, r, rb, about, cfg.eps, cfg.eps_unit, against))
    print(f"PPO training steps/s, n_envs={args.n_envs}, {args.vec_env} vec env, {args.steps} steps per timing, "
          f"median of {args.repeats} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    extra = f"{f'rows={args.rows}':>9}{'batched/role':>14}" if args.rows else ""
    print(f"{'task':<22}{'method':>7}{'bare task':>12}{'role view':>11}{'bare/role':>11}{extra}  victim, against (eps)")
    for task, m, b, r, rb, about, eps, unit, against in rows:
        more = f"{rb:>9.0f}{rb / r:>13.2f}x" if args.rows else ""
        print(f"{task:<22}{m:>7}{b:>12.0f}{r:>11.0f}{b / r:>10.2f}x{more}  {about}, {against} (eps {eps:g} {unit})")


if __name__ == "__main__":
    main()
