"""Robust Sarsa: a robust Q of a fixed victim policy, for SA_DDPG's RS attack (Zhang et al. 2020, Sec. 6).

As SA_DDPG's ``train_sarsa.py`` / ``sarsa_ddpg.py``:

1. collect ``sample_size`` transitions with the victim's deterministic action plus Ornstein-Uhlenbeck noise
   (sigma 0.2, reset at episode ends), clipped to the action space;
2. train the critic only (the policy is fixed) for ``num_steps`` minibatch steps on that replay: Sarsa target
   ``r + gamma (1 - done) Q'(s', pi(s'))`` with the target network ``Q'`` soft-updated at rate ``tau``, loss
   ``0.5 (Q(s, a) - target)^2`` plus ``reg * mean(Q_ub - Q_lb)``, the spread of Q over the box
   ``a +- action_eps * action_scale`` (and ``s +- state_eps * obs_scale``); ``action_eps`` ramps linearly from
   ``action_eps_start`` to ``action_eps_end`` over ``action_eps_steps`` critic steps from ``action_eps_start_step``.

Difference from SA_DDPG: its bounds come from auto_LiRPA's CROWN-IBP with a mixing weight that ramps from
CROWN to pure IBP; here they are IBP (interval bound propagation) throughout, the end point of its schedule.
The critic is Linear(N + M, 400), ReLU, Linear(400, 300), ReLU, Linear(300, 1) on ``concat(obs, act)`` (SA_DDPG's).

``--ship`` copies the result next to the victim (``policies/NAME.sarsa.model``) and names it on the victim's
card (``sarsa``), where the ``rs`` and ``rs-mad`` attackers find it.

A run folder holds ``config.json``, ``progress.csv``, ``checkpoint/`` (critic, target, Adam state as tensors,
the replay as ``.npz``; loaded with ``weights_only=True`` and ``allow_pickle=False``: nothing is unpickled) and,
at the end, ``sarsa.model`` (``fc_critic.{0,2,4}`` weights, SA_DDPG's key names) with ``sarsa.json``.
Re-running the same command resumes from the checkpoint; a different config in the same folder is refused.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from osrl_arena.artifacts import load_tensors, package_versions, write_atomically
from osrl_arena.errors import ArenaError


@dataclass(frozen=True)
class SarsaConfig:
    """Settings of one robust-Sarsa run (SA_DDPG's defaults; per-task values on its released file names)."""

    victim: str
    sample_size: int = 100_000
    num_steps: int = 30_000
    reg: float = 1.0
    action_eps_start: float = 0.0
    action_eps_end: float = 0.3
    action_eps_steps: int = 10_000
    action_eps_start_step: int = 10_000
    state_eps: float = 0.0
    batch_size: int = 64
    lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.01
    noise_sigma: float = 0.2
    hidden: tuple[int, int] = (400, 300)
    seed: int = 0
    checkpoint_every: int = 5_000
    max_episode_steps: int = 0  # 0: the task's own limit

    def __post_init__(self) -> None:
        for name in ("sample_size", "num_steps", "batch_size", "checkpoint_every", "action_eps_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ArenaError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        for name in ("reg", "action_eps_start", "action_eps_end", "state_eps", "lr", "tau", "noise_sigma"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ArenaError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ArenaError(f"--gamma must be in [0, 1), got {self.gamma!r}")
        for name in ("action_eps_start_step", "max_episode_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ArenaError(
                    f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}"
                    + (" (0: the task's own limit)" if name == "max_episode_steps" else "")
                )

    def action_eps(self, step: int) -> float:
        frac = min(max((step - self.action_eps_start_step) / self.action_eps_steps, 0.0), 1.0)
        return self.action_eps_start + frac * (self.action_eps_end - self.action_eps_start)


def _critic(n_in: int, hidden: tuple[int, int], seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(n_in, hidden[0]), nn.ReLU(), nn.Linear(hidden[0], hidden[1]), nn.ReLU(), nn.Linear(hidden[1], 1))


def interval_bounds(net: nn.Sequential, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """IBP bounds of a Linear/ReLU chain on the box ``[lo, hi]`` (rows independent), differentiable."""
    center, radius = (hi + lo) / 2, (hi - lo) / 2
    for layer in net:
        if isinstance(layer, nn.Linear):
            center = layer(center)
            radius = radius @ layer.weight.abs().T
        elif isinstance(layer, nn.ReLU):
            low, high = torch.relu(center - radius), torch.relu(center + radius)
            center, radius = (high + low) / 2, (high - low) / 2
        else:  # pragma: no cover - the critic is built here
            raise TypeError(f"interval_bounds: unsupported layer {layer}")
    return center - radius, center + radius


class _OU:
    """Ornstein-Uhlenbeck noise (theta 0.15, dt 0.01, as DeepRL's), one process per env row."""

    def __init__(self, shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> None:
        self.sigma, self.rng = sigma, rng
        self.x = np.zeros(shape)

    def sample(self) -> np.ndarray:
        self.x = self.x + 0.15 * (0.0 - self.x) * 0.01 + self.sigma * np.sqrt(0.01) * self.rng.standard_normal(self.x.shape)
        return self.x

    def reset(self, rows: np.ndarray) -> None:
        self.x[rows] = 0.0


def collect(victim: Any, task: str, cfg: SarsaConfig, n_envs: int = 8) -> dict[str, np.ndarray]:
    """``sample_size`` transitions of the victim's action + OU noise on ``task`` (seeded), as arrays."""
    import gymnasium as gym

    kwargs = {"max_episode_steps": cfg.max_episode_steps} if cfg.max_episode_steps else {}
    envs = [gym.make(task, **kwargs) for _ in range(n_envs)]
    rng = np.random.default_rng([cfg.seed, 0x5A25A])
    reset_seeds = np.random.default_rng([cfg.seed, 0xE9])  # one stream of episode seeds, all from cfg.seed
    obs = np.stack([env.reset(seed=int(reset_seeds.integers(2**31)))[0] for env in envs]).astype(np.float64)
    low, high = envs[0].action_space.low, envs[0].action_space.high
    noise = _OU((n_envs, low.shape[0]), cfg.noise_sigma, rng)
    out: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "done")}
    try:
        while len(out["obs"]) < cfg.sample_size:
            act = np.clip(np.asarray(victim.act(obs), dtype=np.float64) + noise.sample(), low, high)
            ended = np.zeros(n_envs, dtype=bool)
            for i, env in enumerate(envs):
                x, r, term, trunc, _ = env.step(act[i])
                for k, v in zip(out, (obs[i].copy(), act[i], float(r), np.asarray(x, dtype=np.float64), float(term))):
                    out[k].append(v)
                if term or trunc:
                    x, _ = env.reset(seed=int(reset_seeds.integers(2**31)))
                    ended[i] = True
                obs[i] = x
            noise.reset(ended)
    finally:
        for env in envs:
            env.close()
    return {k: np.asarray(v[: cfg.sample_size], dtype=np.float32) for k, v in out.items()}


def _save_tensors(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _load_tensors(path: Path) -> Any:
    return load_tensors(path.read_bytes(), str(path), "delete the run's checkpoint/ folder to restart the run")


def train_sarsa(cfg: SarsaConfig, run_dir: Path, victim: Any = None, log: Any = print) -> Path:
    """Train (or resume) a robust-Sarsa critic of ``cfg.victim`` in ``run_dir``; returns ``RUN/sarsa.json``."""
    if victim is None:
        from osrl_arena.victims import load_victim

        victim = load_victim(cfg.victim)
    task = victim.task
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path, ckpt = run_dir / "config.json", run_dir / "checkpoint"
    config = {**asdict(cfg), "hidden": list(cfg.hidden), "victim_sha256": victim.sha256, "task": task}
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old != config:
            diff = sorted(k for k in config if old.get(k) != config[k])
            raise ArenaError(f"{run_dir} holds a run with other settings ({', '.join(diff)}); pick a new --run folder")
    else:
        cfg_path.write_text(json.dumps(config, indent=1) + "\n")
    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    n, m = victim.obs_dim, victim.act_dim
    obs_scale = np.asarray((victim.card or {}).get("obs_scale") or np.zeros(n), dtype=np.float32)
    act_scale = np.asarray((victim.card or {}).get("action_std") or (victim.act_high - victim.act_low) / 2, dtype=np.float32)
    q = _critic(n + m, tuple(cfg.hidden), cfg.seed)
    target = _critic(n + m, tuple(cfg.hidden), cfg.seed)
    target.load_state_dict(q.state_dict())
    opt = torch.optim.Adam(q.parameters(), lr=cfg.lr)
    step, start = 0, time.time()
    if (ckpt / "state.pt").exists():
        state = _load_tensors(ckpt / "state.pt")
        q.load_state_dict(state["q"])
        target.load_state_dict(state["target"])
        opt.load_state_dict(state["opt"])
        step = int(state["step"])
        with np.load(ckpt / "replay.npz", allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        log(f"resumed at critic step {step} of {cfg.num_steps}")
    else:
        t0 = time.time()
        data = collect(victim, task, cfg)
        ckpt.mkdir(exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **data)
        write_atomically([(ckpt / "replay.npz", buf.getvalue())])
        log(f"collected {len(data['obs'])} transitions ({time.time() - t0:.1f}s)")
    tensors = {k: torch.as_tensor(v) for k, v in data.items()}
    with torch.no_grad():  # the policy is fixed: its next actions once
        next_act = torch.cat([victim.actor(tensors["next_obs"][i : i + 4096]) for i in range(0, len(data["obs"]), 4096)])
    o_scale, a_scale = torch.as_tensor(obs_scale), torch.as_tensor(act_scale)
    progress = run_dir / "progress.csv"
    new_file = not progress.exists()
    with progress.open("a", newline="") as fh:
        writer = csv.writer(fh)
        if new_file:
            writer.writerow(["step", "td_loss", "reg_loss", "action_eps", "q_mean", "wall_s"])
        while step < cfg.num_steps:
            if step % cfg.checkpoint_every == 0:  # one minibatch stream per checkpoint interval: a resume replays it
                rng = np.random.default_rng([cfg.seed, 0xBA7C, step // cfg.checkpoint_every])
            idx = torch.as_tensor(rng.integers(0, len(data["obs"]), cfg.batch_size))
            s, a, r = tensors["obs"][idx], tensors["act"][idx], tensors["rew"][idx, None]
            with torch.no_grad():
                y = r + cfg.gamma * (1.0 - tensors["done"][idx, None]) * target(torch.cat([tensors["next_obs"][idx], next_act[idx]], -1))
            qa = q(torch.cat([s, a], -1))
            td = 0.5 * (qa - y).pow(2).mean()
            eps_a = cfg.action_eps(step)
            reg = torch.zeros(())
            if cfg.reg > 1e-5 and (eps_a > 0 or cfg.state_eps > 0):
                rad = torch.cat([cfg.state_eps * o_scale.expand_as(s), eps_a * a_scale.expand_as(a)], -1)
                x = torch.cat([s, a], -1)
                lb, ub = interval_bounds(q, x - rad, x + rad)
                reg = (ub - lb).mean()
            loss = td + cfg.reg * reg
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                for p_t, p in zip(target.parameters(), q.parameters()):
                    p_t.mul_(1.0 - cfg.tau).add_(cfg.tau * p)
            step += 1
            if step % 1000 == 0 or step == cfg.num_steps:
                writer.writerow([step, f"{td.item():.6g}", f"{reg.item():.6g}", f"{eps_a:.6g}", f"{qa.mean().item():.6g}",
                                 f"{time.time() - start:.1f}"])
                fh.flush()
            if step % cfg.checkpoint_every == 0 or step == cfg.num_steps:
                blob = _save_tensors({"q": q.state_dict(), "target": target.state_dict(), "opt": opt.state_dict(), "step": step})
                write_atomically([(ckpt / "state.pt", blob)])
    critic = {f"fc_critic.{i}.{p}": t.detach().clone() for i, layer in zip((0, 2, 4), (q[0], q[2], q[4])) for p, t in (("weight", layer.weight), ("bias", layer.bias))}
    blob = _save_tensors(critic)
    card = {
        "format": "osrl_arena robust-Sarsa critic v1",
        "victim": getattr(victim, "name", cfg.victim),
        "victim_sha256": victim.sha256,
        "task": task,
        "file": "sarsa.model",
        "sha256": hashlib.sha256(blob).hexdigest(),
        "settings": {"start": cfg.action_eps_start, "end": cfg.action_eps_end, "steps": float(cfg.action_eps_steps),
                     "start_step": float(cfg.action_eps_start_step), "reg": cfg.reg},
        "config": config,
        "bounds": "IBP",
        "versions": package_versions(("torch", "gymnasium", "mujoco", "numpy")),
    }
    write_atomically([(run_dir / "sarsa.model", blob), (run_dir / "sarsa.json", (json.dumps(card, indent=1) + "\n").encode())])
    return run_dir / "sarsa.json"




def ship_sarsa(run_dir: Path, victim: Any, overwrite: bool = False) -> Path:
    """Copy ``RUN/sarsa.model`` beside the victim and name it on the victim's card; returns the card's path."""
    card_path = Path(victim.path).with_suffix(".json")
    entry = json.loads((run_dir / "sarsa.json").read_text())
    if entry["victim_sha256"] != victim.sha256:
        raise ArenaError(f"{run_dir} trained a critic for another policy (sha256 {entry['victim_sha256'][:12]}...)")
    card = json.loads(card_path.read_text())
    if card.get("sarsa") and not overwrite:
        raise ArenaError(f"victim {victim.name} already has a robust-Sarsa critic ({card['sarsa']['file']}); pass --overwrite")
    blob = (run_dir / "sarsa.model").read_bytes()
    target = card_path.with_name(f"{card_path.stem}.sarsa.model")
    card["sarsa"] = {"file": target.name, "sha256": hashlib.sha256(blob).hexdigest(), "settings": entry["settings"],
                     "origin_path": f"osrl-arena train-sarsa ({entry['bounds']} bounds)", "config": entry["config"]}
    write_atomically([(target, blob), (card_path, (json.dumps(card, indent=1, allow_nan=False) + "\n").encode())])
    return card_path


__all__ = ["SarsaConfig", "collect", "interval_bounds", "ship_sarsa", "train_sarsa"]
