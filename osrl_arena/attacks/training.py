"""Training learned attackers (ATLA / SA-RL style) and learned shields: PPO in a role view, resumable.

Zhang et al. (2021), "Robust RL on State Observations with Learned Optimal Adversary", show that the
strongest observation attack on a fixed policy is itself an RL policy: an MDP whose state is the true
observation, whose action is the perturbation and whose reward is the negative task reward. The attacker
role view (:func:`osrl_arena.env.role.role_env`) is exactly that MDP, with a fixed victim and shield, so
the attacker trains with stable-baselines3's PPO as on any Gymnasium env.

With ``method="paad"`` PPO learns PA-AD's director instead (Sun et al. 2022): in
:class:`osrl_arena.attacks.paad.DirectorView` its action is a direction in the victim's action space, and
PA-AD's gradient actor turns it into the perturbation; the card says ``method: "paad"``, so
``make_attacker("learned:...", victim)`` plays it as :class:`~osrl_arena.attacks.paad.PAAD`.

With ``role="shield"`` PPO learns a shield instead, in the shield role view against a fixed victim and a fixed
attacker (a pool ``mix(A:w,...)`` plays one member per episode): its reward is the task reward, it never sees
the truth, and its action is a correction of x~ (:mod:`osrl_arena.shields.learned`). The card says
``role: "shield"``, so ``make_shield("learned:...", victim)`` plays it. This lives with the attacks because a
shield's training needs its attackers. The best model of a shield run is the one with the highest periodic
victim return; of an attacker run, the lowest.

A run lives in one folder (the layout of :mod:`osrl_arena.victims.training`)::

    RUN/config.json                 the RoleTrainConfig (task and eps resolved)
    RUN/checkpoint/state-STEPS.pt   PPO's policy, Adam state and counters: tensors only (not committed)
    RUN/checkpoint/meta.json        written last: format, timesteps, accumulated wall seconds, best evaluation
                                    so far and, with ``normalize``, the VecNormalize statistics (plain JSON)
    RUN/best/model.zip              the model with the best periodic victim return so far (+ score.json)
    RUN/final.zip, RUN/final.json   the model at the end of training
    RUN/snapshots/step-STEPS.zip    with ``snapshot_every``: the policy every that many steps (+ _obs_norm.json),
                                    what a scan selects among (:mod:`osrl_arena.attacks.scan`); ship one with
                                    ``which="step-STEPS"``
    RUN/progress.csv                one line per evaluation: timesteps, wall s, mean and std victim return
    RUN/tb/                         TensorBoard logs

Running the same command again resumes from ``RUN/checkpoint`` through :mod:`osrl_arena.checkpoints`: a fresh
PPO is built from the run's config and the tensors are loaded into it (``torch.load(weights_only=True)``):
nothing is unpickled. PPO keeps no replay buffer, so nothing is lost but the rollout in progress: the resumed
run starts fresh episodes, seeded from ``seed + timesteps``, so it is deterministic but not bit-identical to an
uninterrupted run. A checkpoint of the older pickle-based format (``model.zip``, resumed with SB3's ``load``)
is refused in one line: use a new ``--run`` folder, or delete ``RUN/checkpoint`` to train again from step 0.
Checkpoints and evaluations happen between rollouts, where the model has trained on every step it counts.

With ``normalize`` the observations go through VecNormalize; its statistics are baked into the shipped
card (``obs_mean``, ``obs_var``, ...), which the safe loader applies, so the shipped attacker needs nothing
else. Rewards are then normalised too (that only shapes training). Without it (the default) nothing needs
baking.

:func:`ship_role` writes ``POLICIES/NAME.zip`` and its card ``NAME.json`` (``role: attacker`` or ``shield``).
An attacker card's ``evaluation`` holds the victim's return under the shipped attacker, without attack and
under uniform noise at the same eps, over the same seeded episodes. A shield card's holds the victim's return
behind the shipped shield and behind ``passthrough``, under the run's attacker and without attack.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shlex
import tempfile
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping

import gymnasium as gym
import numpy as np

from osrl_arena.attacks.learned import ACTS, METHODS
from osrl_arena.attacks.registry import calibrate_timed, needs_shield
from osrl_arena.attacks.shaping import SHAPINGS
from osrl_arena.env.tasks import get_task
from osrl_arena.env.threat import SCHEDULES

VEC_ENVS = ("subproc", "dummy")
LR_SCHEDULES = ("constant", "linear")
#: The roles a run may train, and the config fields a role's command does not take (the role itself, and what
#: only the other role's runs use).
TRAINED_ROLES = ("attacker", "shield")
NOT_FOR_ROLE = {"attacker": ("role", "attacker"), "shield": ("role", "shield", "method", "paad_steps", "shaping")}
#: Units of eps a run may use (as a tournament block: raw, or the victim card's obs_scale).
EPS_UNITS = ("raw", "scale")
_CARD_FORMAT = {"attacker": "osrl_arena attacker card v1", "shield": "osrl_arena shield card v1"}
#: Seeds of the periodic evaluation episodes (kept apart from the shipping evaluation's 0, 1, ...).
EVAL_SEED = 10_000


@dataclass
class RoleTrainConfig:
    """What a training run of an attacker or a shield needs; saved next to the run as ``config.json``."""

    victim: str = field(metadata={"help": "the fixed victim: a shipped name (policies/NAME.zip) or a path to its zip"})
    role: str = field(default="attacker", metadata={"help": "the role trained: attacker or shield"})
    shield: str = field(default="passthrough", metadata={"help": "the fixed shield preset (osrl_arena.shields.presets), or a mixed defence \"mix(PRESET:WEIGHT,...)\" (one member per episode)"})
    attacker: str = field(default="none", metadata={"help": "the fixed attacker of a shield run (osrl_arena.attacks.registry), or a pool \"mix(NAME:WEIGHT,...)\" (one member per episode)"})
    task: str | None = field(default=None, metadata={"help": "Gymnasium id (default: the victim card's task)"})
    eps: float | None = field(default=None, metadata={"help": "L-inf budget in eps_unit (default: the task's middle paper eps)"})
    eps_unit: str = field(default="raw", metadata={"help": "unit of eps: raw, or scale (SA_DDPG's per-feature units: the victim card's obs_scale)"})
    attack_rate: float = field(default=1.0, metadata={"help": "rho, the fraction of steps that may be attacked"})
    schedule: str = field(default="bernoulli", metadata={"help": "attack schedule: " + ", ".join(SCHEDULES)})
    method: str = field(default="rl", metadata={"help": "what PPO learns: rl, the perturbation itself (SA-RL / ATLA); paad, a direction in the victim's action space that PA-AD's gradient actor turns into the perturbation (osrl_arena.attacks.paad)"})
    paad_steps: int = field(default=10, metadata={"help": "PGD steps of PA-AD's actor (method paad)"})
    history: int = field(default=1, metadata={"help": "stack the last k attacker observations (supersuit)"})
    shaping: str = field(default="none", metadata={"help": "reward shaping of an attacker run: none, or victim-q (potential -Q_victim(x, pi(x)), for tasks whose attacked return is constant early on; osrl_arena.attacks.shaping)"})
    max_episode_steps: int | None = field(default=None, metadata={"help": "episode length T (default: the task's)"})
    timesteps: int = field(default=300_000, metadata={"help": "total environment steps (all envs together)"})
    seed: int = field(default=0, metadata={"help": "seed of PPO, its envs and its minibatches"})
    n_envs: int = field(default=2, metadata={"help": "parallel envs"})
    rows: int = field(default=1, metadata={"help": "episodes per env in lockstep (the batched role view: the fixed agents act once per turn for all rows; PPO's envs = rows; needs n_envs 1)"})
    vec_env: str = field(default="subproc", metadata={"help": "subproc (one process per env) or dummy (in process)"})
    net_arch: list[int] = field(default_factory=lambda: [64, 64], metadata={"help": "hidden sizes of pi and vf"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    lr_schedule: str = field(default="constant", metadata={"help": "learning-rate schedule: constant, or linear (annealed from learning_rate to 0 over timesteps, as ATLA's adversaries)"})
    n_steps: int = field(default=1024, metadata={"help": "rollout steps per env between updates"})
    batch_size: int = field(default=256, metadata={"help": "PPO minibatch size"})
    n_epochs: int = field(default=10, metadata={"help": "PPO epochs per rollout"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_range: float = field(default=0.2, metadata={"help": "PPO clip range"})
    ent_coef: float = field(default=0.0, metadata={"help": "entropy bonus"})
    log_std_init: float = field(default=0.0, metadata={"help": "initial log std of the Gaussian policy"})
    normalize: bool = field(default=False, metadata={"help": "VecNormalize observations (baked into the card) and rewards"})
    checkpoint_every: int = field(default=20_000, metadata={"help": "checkpoint every this many steps"})
    eval_every: int = field(default=20_000, metadata={"help": "evaluate every this many steps"})
    eval_episodes: int = field(default=5, metadata={"help": "episodes per periodic evaluation"})
    snapshot_every: int = field(default=0, metadata={"help": "keep the policy every this many steps as RUN/snapshots/step-STEPS.zip, for selection among checkpoints (0: none)"})
    torch_threads: int = field(default=1, metadata={"help": "torch threads per process"})

    def __post_init__(self) -> None:
        if self.role not in TRAINED_ROLES:
            raise ValueError(f"role must be one of {', '.join(TRAINED_ROLES)}, got {self.role!r}")
        if self.role == "attacker" and self.attacker != "none":
            raise ValueError(f"an attacker run trains the attacker, so it takes no fixed attacker (got {self.attacker!r})")
        if self.role == "shield":
            if self.shield != "passthrough":
                raise ValueError(f"a shield run trains the shield, so it takes no fixed shield (got {self.shield!r})")
            if self.method != "rl":
                raise ValueError(f"method {self.method!r} is an attacker's; a shield run learns its corrections directly (rl)")
            if needs_shield(self.attacker):
                raise ValueError(
                    f"a shield run's attacker {self.attacker!r} is white-box on a fixed shield, but here the shield is "
                    "the policy being trained; use attackers that do not adapt to the shield (rs, sa-critic, learned:...)"
                )
        if self.task is not None:
            get_task(self.task)
        if self.eps is not None and not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if not 0.0 <= self.attack_rate <= 1.0:
            raise ValueError(f"attack_rate must be in [0, 1], got {self.attack_rate}")
        if self.eps_unit not in EPS_UNITS:
            raise ValueError(f"eps_unit must be one of {', '.join(EPS_UNITS)}, got {self.eps_unit!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")
        if self.shaping not in SHAPINGS:
            raise ValueError(f"shaping must be one of {', '.join(SHAPINGS)}, got {self.shaping!r}")
        if self.shaping != "none" and self.role != "attacker":
            raise ValueError(f"shaping {self.shaping!r} shapes an attacker's reward; a shield run takes none")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.snapshot_every < 0:
            raise ValueError(f"snapshot_every must be >= 0 (0: no snapshots), got {self.snapshot_every}")
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"vec_env must be one of {', '.join(VEC_ENVS)}, got {self.vec_env!r}")
        positive = ("paad_steps", "history", "timesteps", "n_envs", "rows", "n_steps", "batch_size", "n_epochs", "checkpoint_every",
                    "eval_every", "eval_episodes", "torch_threads")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.rows > 1 and self.n_envs != 1:
            raise ValueError(
                f"rows {self.rows} plays the role view batched in one process, so n_envs must be 1, got {self.n_envs}: "
                f"pass --n-envs 1 (PPO's envs are the {self.rows} rows)"
            )
        if self.rows > 1 and self.method != "rl":
            raise ValueError(f"rows > 1 batches the plain role view; method {self.method!r} trains with rows 1")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        if not self.net_arch or min(self.net_arch) < 1:
            raise ValueError(f"net_arch must be a non-empty list of positive sizes, got {self.net_arch}")

    def arena_kwargs(self, victim: Any = None) -> dict[str, Any]:
        """The arena's settings; with ``eps_unit="scale"``, ``victim`` (whose card holds ``obs_scale``) too."""
        kw: dict[str, Any] = dict(eps=self.eps, attack_rate=self.attack_rate, schedule=self.schedule,
                                  eps_unit=self.eps_unit)
        if self.eps_unit == "scale":
            scale = (getattr(victim, "card", None) or {}).get("obs_scale")
            if scale is None:
                raise ValueError(
                    f"eps_unit 'scale' needs the victim card's obs_scale (SA_DDPG's per-feature units), and victim "
                    f"{self.victim!r} has none: use eps_unit 'raw' or an imported SA_DDPG victim"
                )
            kw["obs_scale"] = np.asarray(scale, dtype=np.float64)
        if self.max_episode_steps is not None:
            kw["max_episode_steps"] = self.max_episode_steps
        return kw


# A run may be extended or checkpointed, evaluated and parallelised differently; anything else is another run.
FREE_FIELDS = ("timesteps", "checkpoint_every", "eval_every", "eval_episodes", "vec_env", "torch_threads",
                "snapshot_every")


def resolve_config(cfg: RoleTrainConfig) -> RoleTrainConfig:
    """``cfg`` with ``task`` (the victim card's) and ``eps`` (the task's middle paper eps) filled in.

    Raises:
        ArtifactError, ConfigError (ValueErrors): the victim cannot be loaded or plays another task than
            ``cfg.task``; the shield preset is unknown or its dynamics model is not in ``policies/``.
    """
    from osrl_arena.victims.sb3 import load_victim

    victim = load_victim(cfg.victim, task=cfg.task)
    task = cfg.task or victim.task
    if task is None:
        raise ValueError(f"victim {cfg.victim!r} has no card naming its task; pass --task")
    eps = cfg.eps if cfg.eps is not None else get_task(task).middle_eps
    resolved = dataclasses.replace(cfg, task=task, eps=float(eps))
    # Here, in the main process, so that a bad preset, a missing dynamics model or a victim without
    # obs_scale is one clear error rather than a crashed SubprocVecEnv worker.
    resolved.arena_kwargs(_agents(resolved)[0])
    return resolved


def _agents(cfg: RoleTrainConfig) -> tuple[Any, Any, Any]:
    """A fresh victim, shield and attacker for one env (agents keep per-episode state: never share them).

    The shield of a shield run is ``passthrough`` (the reference it is evaluated against)."""
    from osrl_arena.attacks.registry import make_attacker
    from osrl_arena.shields.presets import make_shield
    from osrl_arena.victims.sb3 import load_victim

    victim = load_victim(cfg.victim, task=cfg.task)
    return victim, make_shield(cfg.shield, victim.name), make_attacker(cfg.attacker, victim)


def make_role_env(cfg: RoleTrainConfig, monitor: bool = True, shaped: bool = True) -> gym.Env:
    """The ``cfg.role`` view of ``cfg`` (task and eps resolved), with its own victim and shield or attacker;
    ``shaped``: with ``cfg.shaping``'s reward (what training sees; evaluations play the plain view)."""
    from osrl_arena.attacks.shaping import shape
    from osrl_arena.env.role import RoleEnv, stack_history

    victim, others = _fixed_agents(cfg)
    env: gym.Env = RoleEnv(str(cfg.task), cfg.role, others, **cfg.arena_kwargs(victim))
    if cfg.role == "shield":
        calibrate_timed(others["attacker"], victim, env.spec_)
    if shaped:
        env = shape(env, cfg.shaping, victim, cfg.gamma, env.spec_.obs_dim, batched=False)
    if cfg.method == "paad":
        from osrl_arena.attacks.paad import DirectorView

        env = DirectorView(env, victim, steps=cfg.paad_steps)
    env = stack_history(env, cfg.history)
    if monitor:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env)  # episode returns for TensorBoard's rollout/ep_rew_mean (= ∓ victim return)
    return env


def _fixed_agents(cfg: RoleTrainConfig) -> tuple[Any, dict[str, Any]]:
    """The victim and the fixed agents of one role view of ``cfg`` (in this process: one torch thread each)."""
    import torch

    # Also runs in SubprocVecEnv workers: one torch thread each, as in the main process (osrl_arena.cli).
    torch.set_num_threads(cfg.torch_threads)
    victim, shield, attacker = _agents(cfg)
    others = {"victim": victim, "shield": shield} if cfg.role == "attacker" else {"victim": victim, "attacker": attacker}
    return victim, others


def make_batch_role_env(cfg: RoleTrainConfig, rows: int | None = None, monitor: bool = True,
                        shaped: bool = True) -> Any:
    """The batched role view of ``cfg`` (:class:`osrl_arena.env.batch_role.BatchRoleEnv`, ``rows`` episodes in
    lockstep, default ``cfg.rows``), shaped, monitored and stacked as :func:`make_role_env`'s envs are in SB3's
    vec envs."""
    from stable_baselines3.common.vec_env import VecFrameStack, VecMonitor

    from osrl_arena.attacks.shaping import shape
    from osrl_arena.env.batch_role import BatchRoleEnv

    victim, others = _fixed_agents(cfg)
    venv = BatchRoleEnv(str(cfg.task), cfg.role, others, rows=cfg.rows if rows is None else rows,
                        **cfg.arena_kwargs(victim))
    if cfg.role == "shield":
        calibrate_timed(others["attacker"], victim, venv.spec_)
    if shaped:
        venv = shape(venv, cfg.shaping, victim, cfg.gamma, venv.spec_.obs_dim, batched=True)
    if monitor:
        venv = VecMonitor(venv)
    return VecFrameStack(venv, cfg.history) if cfg.history > 1 else venv


def _env_from_dict(config: dict[str, Any]) -> gym.Env:
    # Top-level and fed a plain dict, so SubprocVecEnv's forkserver workers can unpickle it.
    return make_role_env(RoleTrainConfig(**config))


def make_vec_env(cfg: RoleTrainConfig, n_envs: int | None = None, vec_env: str | None = None) -> Any:
    """``n_envs`` role views of ``cfg`` in SB3's SubprocVecEnv (one process each) or DummyVecEnv; with ``rows > 1``
    the batched view (:func:`make_batch_role_env`)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if cfg.rows > 1:
        return make_batch_role_env(cfg)
    n = cfg.n_envs if n_envs is None else n_envs
    fns: list[Callable[[], gym.Env]] = [partial(_env_from_dict, asdict(cfg)) for _ in range(n)]
    if (vec_env or cfg.vec_env) == "subproc":
        return SubprocVecEnv(fns)
    return DummyVecEnv(fns)


# ------------------------------------------------------------------------------------ normalisation


def _norm_stats(venv: Any) -> dict[str, Any] | None:
    from stable_baselines3.common.vec_env import VecNormalize

    if not isinstance(venv, VecNormalize):
        return None
    return {
        "obs_mean": venv.obs_rms.mean.tolist(),
        "obs_var": venv.obs_rms.var.tolist(),
        "obs_count": float(venv.obs_rms.count),
        "ret_mean": float(np.asarray(venv.ret_rms.mean)),
        "ret_var": float(np.asarray(venv.ret_rms.var)),
        "ret_count": float(venv.ret_rms.count),
        "clip_obs": float(venv.clip_obs),
        "obs_epsilon": float(venv.epsilon),
    }


def _load_norm_stats(venv: Any, stats: Mapping[str, Any]) -> None:
    venv.obs_rms.mean = np.asarray(stats["obs_mean"], dtype=np.float64)
    venv.obs_rms.var = np.asarray(stats["obs_var"], dtype=np.float64)
    venv.obs_rms.count = float(stats["obs_count"])
    venv.ret_rms.mean = np.float64(stats["ret_mean"])
    venv.ret_rms.var = np.float64(stats["ret_var"])
    venv.ret_rms.count = float(stats["ret_count"])


def _normalize(obs: np.ndarray, stats: Mapping[str, Any] | None) -> np.ndarray:
    """VecNormalize's observation transform (the same the safe loader applies from the card)."""
    if stats is None:
        return obs
    var = np.asarray(stats["obs_var"]) + float(stats["obs_epsilon"])
    clip = float(stats["clip_obs"])
    return np.clip((obs - np.asarray(stats["obs_mean"])) / np.sqrt(var), -clip, clip)


def _write_json(path: Path, value: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(value, indent=1) + "\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------- evaluation


def evaluate_in_role_env(
    model: Any, env: gym.Env, episodes: int, seed: int, norm: Mapping[str, Any] | None = None, role: str = "attacker"
) -> np.ndarray:
    """Victim returns under ``model`` (deterministic) in a ``role`` view, episode i seeded ``seed + i``.

    Returns:
        float64 array of shape ``(episodes,)``: the task return (an attacker's reward is its negative, a
        shield's the return itself).
    """
    sign = -1.0 if role == "attacker" else 1.0
    returns = np.zeros(episodes)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            action, _ = model.predict(_normalize(np.asarray(obs), norm), deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            returns[i] += sign * float(reward)
            done = bool(terminated or truncated)
    return returns


def evaluate_in_batch_role_env(
    model: Any, venv: Any, seed: int, norm: Mapping[str, Any] | None = None, role: str = "attacker"
) -> np.ndarray:
    """Victim returns under ``model`` (deterministic) over the first episode of each row of a batched role view
    (:func:`make_batch_role_env`) seeded ``seed``: what :func:`evaluate_in_role_env` measures, all rows at once.

    Returns:
        float64 array of shape ``(venv.num_envs,)``.
    """
    sign = -1.0 if role == "attacker" else 1.0
    venv.seed(seed)
    obs = venv.reset()
    returns, live = np.zeros(venv.num_envs), np.ones(venv.num_envs, dtype=bool)
    while live.any():
        action, _ = model.predict(_normalize(np.asarray(obs), norm), deterministic=True)
        obs, reward, dones, _ = venv.step(action)
        returns[live] += sign * reward[live].astype(np.float64)
        live &= ~dones
    return returns


def victim_returns(
    attacker: Any, victim: Any, shield: Any, cfg: RoleTrainConfig, episodes: int, seed: int = 0
) -> np.ndarray:
    """Victim returns of a match over ``episodes`` episodes seeded ``seed, seed + 1, ...`` (the tournament's
    batched engine, exactly :func:`osrl_arena.play_episode` per seed).

    Returns:
        float64 array of shape ``(episodes,)``.
    """
    from osrl_arena.attacks.registry import calibrate_timed
    from osrl_arena.env.arena import ArenaEnv
    from osrl_arena.env.batch import play_batch

    arenas = [ArenaEnv(task=str(cfg.task), **cfg.arena_kwargs(victim)) for _ in range(episodes)]
    for env in arenas[1:]:
        env.spec = arenas[0].spec  # one spec object, so agents are set up once
    attacker.setup(arenas[0].spec)
    calibrate_timed(attacker, victim, arenas[0].spec)  # a timed attacker (or pool member), as make_opponents does
    records = play_batch(attacker, shield, victim, list(range(seed, seed + episodes)), arenas=arenas)
    for env in arenas:
        env.close()
    return np.array([r.return_ for r in records])


# ----------------------------------------------------------------------------------------- training


def _tag(cfg: RoleTrainConfig) -> str:
    against = cfg.shield if cfg.role == "attacker" else cfg.attacker
    return f"[{cfg.role} {Path(cfg.victim).stem} vs {against} eps={cfg.eps:g} rate={cfg.attack_rate:g}]"


def _better(cfg: RoleTrainConfig, mean: float, best: float) -> bool:
    """Is ``mean`` a better periodic victim return than ``best`` for the role trained (lower for an attacker)?"""
    return mean < best if cfg.role == "attacker" else mean > best


def _progress_callback(cfg: RoleTrainConfig, run: Path, meta: dict[str, Any], norm_of: Callable[[], Any]) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class _Progress(BaseCallback):
        """Checkpoints, evaluates, logs and prints between rollouts (see the module docstring)."""

        def __init__(self) -> None:
            super().__init__()
            self.session_start = time.time()
            self.start_wall = float(meta.get("wall_s", 0.0))
            worst = np.inf if cfg.role == "attacker" else -np.inf
            self.best = float(meta["best"]) if meta.get("best") is not None else worst
            self.last_ck = self.last_eval = self.last_snapshot = int(meta.get("timesteps", 0))
            self.session_steps0 = self.last_ck
            self.eval_env: gym.Env | None = None

        def wall(self) -> float:
            return self.start_wall + (time.time() - self.session_start)

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            self.between_rollouts()

        def between_rollouts(self, final: bool = False) -> None:
            t = self.model.num_timesteps
            if final or t // cfg.eval_every > self.last_eval // cfg.eval_every:
                self.evaluate()
            if final or t // cfg.checkpoint_every > self.last_ck // cfg.checkpoint_every:
                self.save_checkpoint()
            if cfg.snapshot_every and t // cfg.snapshot_every > self.last_snapshot // cfg.snapshot_every:
                self.save_snapshot()

        def save_snapshot(self) -> None:
            t = self.last_snapshot = self.model.num_timesteps
            folder = run / "snapshots"
            folder.mkdir(exist_ok=True)
            stats = norm_of()
            if stats is not None:  # the statistics first: a snapshot is its zip, which names the step
                _write_json(folder / f"step-{t}_obs_norm.json", stats)
            tmp = folder / f".step-{t}.zip.tmp"
            self.model.save(tmp)
            os.replace(tmp, folder / f"step-{t}.zip")

        def evaluate(self) -> None:
            t = self.model.num_timesteps
            self.last_eval = t
            if cfg.rows > 1:  # the batched view's runs evaluate batched too: one row per episode
                if self.eval_env is None:
                    self.eval_env = make_batch_role_env(cfg, rows=cfg.eval_episodes, monitor=False, shaped=False)
                returns = evaluate_in_batch_role_env(self.model, self.eval_env, EVAL_SEED, norm_of(), cfg.role)
            else:
                if self.eval_env is None:
                    self.eval_env = make_role_env(cfg, monitor=False, shaped=False)
                returns = evaluate_in_role_env(self.model, self.eval_env, cfg.eval_episodes, EVAL_SEED, norm_of(),
                                               cfg.role)
            mean, std = float(returns.mean()), float(returns.std())
            with open(run / "progress.csv", "a", newline="") as fh:
                csv.writer(fh).writerow([t, round(self.wall(), 1), round(mean, 2), round(std, 2)])
            self.logger.record("eval/victim_return", mean)
            improved = _better(cfg, mean, self.best)
            if improved:
                self.best = mean
                best = run / "best"
                best.mkdir(exist_ok=True)
                self.model.save(best / "model.zip")
                stats = norm_of()
                if stats is not None:
                    _write_json(best / "obs_norm.json", stats)
                _write_json(best / "score.json", {"timesteps": t, "mean": mean, "std": std, "wall_s": self.wall()})
            rate = (t - self.session_steps0) / max(1e-9, time.time() - self.session_start)
            eta = max(0, cfg.timesteps - t) / max(rate, 1e-9)
            print(
                f"{_tag(cfg)} {t}/{cfg.timesteps} steps | victim return {mean:.1f} ± {std:.1f} over "
                f"{cfg.eval_episodes} episodes{' (best)' if improved else ''} | {rate:.0f} steps/s, "
                f"elapsed {self.wall() / 60:.1f} min, ETA {eta / 60:.1f} min",
                flush=True,
            )

        def save_checkpoint(self) -> None:
            from osrl_arena import checkpoints

            t = self.last_ck = self.model.num_timesteps
            ck = run / "checkpoint"
            ck.mkdir(parents=True, exist_ok=True)
            # Temporary names, then renames: a kill mid-save leaves the previous checkpoint whole. The
            # meta file goes last: it names the step the state belongs to and holds the statistics.
            checkpoints.save_state(self.model, checkpoints.state_path(ck, t))
            best = self.best if np.isfinite(self.best) else None
            _write_json(ck / "meta.json", {"format": checkpoints.FORMAT, "timesteps": t, "wall_s": self.wall(),
                                           "best": best, "obs_norm": norm_of()})
            checkpoints.remove_other_steps(ck, t)

    return _Progress()


@dataclass(frozen=True)
class _Linear:
    """A learning rate annealed linearly to 0: ``start * progress_remaining`` (picklable, unlike a lambda)."""

    start: float

    def __call__(self, progress_remaining: float) -> float:
        return self.start * progress_remaining


def _ppo(cfg: RoleTrainConfig, venv: Any, tb: str) -> Any:
    from stable_baselines3 import PPO

    # SB3 calls the schedule with the progress remaining, 1 - steps / total steps (total: cfg.timesteps, also
    # on a resumed run), so the linear schedule anneals to 0 at cfg.timesteps.
    lr: Any = cfg.learning_rate if cfg.lr_schedule == "constant" else _Linear(cfg.learning_rate)
    return PPO(
        "MlpPolicy",
        venv,
        learning_rate=lr,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        policy_kwargs=dict(net_arch=list(cfg.net_arch), log_std_init=cfg.log_std_init),
        seed=cfg.seed,
        tensorboard_log=tb,
        verbose=0,
        device="cpu",
    )


def config_changes(saved: Mapping[str, Any], cfg: RoleTrainConfig) -> list[tuple[str, Any, Any]]:
    """``(field, saved value, cfg's value)`` for each field outside :data:`FREE_FIELDS` where a saved config (as
    JSON gives it back) and ``cfg`` differ; a field the saved one predates has its default (it was made so)."""
    old = {f.name: f.default for f in dataclasses.fields(cfg) if f.default is not dataclasses.MISSING}
    old.update(saved)
    mine = json.loads(json.dumps(asdict(cfg)))
    return [(k, old.get(k), mine.get(k)) for k in sorted(set(old) | set(mine))
            if k not in FREE_FIELDS and old.get(k) != mine.get(k)]


def _check_same_run(run: Path, cfg: RoleTrainConfig) -> None:
    cfg_file = run / "config.json"
    if not cfg_file.exists():
        return
    diff = config_changes(json.loads(cfg_file.read_text()), cfg)
    if diff:
        shown = ", ".join(f"{k}: {was!r} -> {now!r}" for k, was, now in diff)
        raise ValueError(f"{run} holds a run with another config ({shown}); use a new --run folder or delete it")


def train_role(cfg: RoleTrainConfig, run: Path) -> Path:
    """Train (or resume) the attacker or shield of ``cfg`` in folder ``run``; return the path of the final model."""
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from osrl_arena import checkpoints

    cfg = resolve_config(cfg)
    torch.set_num_threads(cfg.torch_threads)
    run.mkdir(parents=True, exist_ok=True)
    _check_same_run(run, cfg)
    ck = run / "checkpoint"
    remedy = f"use a new --run folder, or delete {ck} to train this run again from step 0"
    # ArtifactError for an old pickle-based checkpoint, before anything is written to the run.
    found = checkpoints.find_checkpoint(ck, remedy)
    _write_json(run / "config.json", asdict(cfg))
    venv = make_vec_env(cfg)
    if cfg.normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=cfg.gamma)
    meta: dict[str, Any] = found or {}
    try:
        model = _ppo(cfg, venv, str(run / "tb"))
        if found is not None:
            if cfg.normalize:
                if not isinstance(meta.get("obs_norm"), dict):
                    from osrl_arena.errors import ArtifactError

                    raise ArtifactError(f"{ck / 'meta.json'} lacks the VecNormalize statistics; {remedy}")
                _load_norm_stats(venv, meta["obs_norm"])
            # A fresh PPO of cfg with the checkpoint's tensors (never unpickled).
            state_file = checkpoints.state_path(ck, int(meta["timesteps"]))
            checkpoints.restore_state(model, checkpoints.load_state(state_file, remedy), str(state_file), remedy)
            # Resumed episodes get fresh seeds that depend on the step only, not on the seeds of step 0.
            model.set_random_seed(cfg.seed + model.num_timesteps)
            print(f"{_tag(cfg)} resuming {run} at {model.num_timesteps} steps", flush=True)
        progress = _progress_callback(cfg, run, meta, lambda: _norm_stats(venv))
        remaining = cfg.timesteps - model.num_timesteps
        if remaining > 0:
            model.learn(remaining, callback=progress, reset_num_timesteps=False, tb_log_name="run")
            progress.between_rollouts(final=True)
        final = run / "final.zip"
        model.save(final)
        stats = _norm_stats(venv)
        if stats is not None:
            _write_json(run / "final_obs_norm.json", stats)
        _write_json(run / "final.json", {"timesteps": model.num_timesteps, "wall_s": progress.wall()})
        if progress.eval_env is not None:
            progress.eval_env.close()
    finally:
        venv.close()
    return final


# ---------------------------------------------------------------------------------------- shipping


def train_command(config: Mapping[str, Any], run_dir: str | Path) -> str:
    """The ``osrl-arena train-attacker`` (or ``train-shield``) command line that (re)runs a run with ``config``
    in ``run_dir``."""
    role = config.get("role", "attacker")
    parts = ["osrl-arena", f"train-{role}", "--run", str(run_dir)]
    for key, value in config.items():
        if value is None or value is False or key in NOT_FOR_ROLE[role]:
            continue
        parts.append("--" + key.replace("_", "-"))
        if isinstance(value, list):
            parts.extend(str(v) for v in value)
        elif value is not True:
            parts.append(str(value))
    return shlex.join(parts)


def _attacker_sha256(name: str) -> str:
    """The sha256 of a learned attacker's zip, or ``NAME=SHA;...`` over a pool's learned members (``''``: none)."""
    from osrl_arena.agents import is_mixture, parse_mixture
    from osrl_arena.artifacts import file_sha256

    names = [n for n, _ in parse_mixture(name)] if is_mixture(name) else [name]
    learned = [(n, file_sha256(n[len("learned:"):])) for n in names if n.startswith("learned:")]
    if not is_mixture(name):
        return learned[0][1] if learned else ""
    return ";".join(f"{n}={sha}" for n, sha in learned)


def _summary(returns: np.ndarray) -> dict[str, Any]:
    return {"mean": float(returns.mean()), "std": float(returns.std()), "returns": [float(r) for r in returns]}


def _verify_with_sb3(zip_path: Path, attacker: Any, cfg: RoleTrainConfig, norm: Mapping[str, Any] | None) -> None:
    """The rebuilt policy acts as SB3's own PPO policy holding the same weights, on the (normalised) role-view
    observations (:func:`osrl_arena.victims.sb3.sb3_reference`: nothing is unpickled)."""
    from osrl_arena.errors import ArtifactError
    from osrl_arena.victims.sb3 import read_artifact, sb3_reference

    env = make_role_env(cfg, monitor=False, shaped=False)
    card = attacker.policy.card
    model = sb3_reference("ppo", card["activation"], card["net_arch"], 0, read_artifact(Path(zip_path)).state, env)
    rng = np.random.default_rng(cfg.seed)
    rows = []
    obs, _ = env.reset(seed=cfg.seed)
    for _ in range(64):
        rows.append(np.asarray(obs, dtype=np.float64))
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape))
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
    env.close()
    batch = np.stack(rows)
    expected, _ = model.predict(_normalize(batch, norm), deterministic=True)
    got = attacker.policy.act(batch)
    diff = float(np.max(np.abs(got - expected)))
    if diff > 1e-5:
        raise ArtifactError(f"{zip_path}: the rebuilt attacker differs from SB3's predict by up to {diff:.3g}")


def _shipped_model(run: Path, which: str | None) -> tuple[str, Path, int, float, dict[str, Any] | None]:
    """``(which, model zip, timesteps, wall s, normalisation stats)`` of a run's best or final model."""
    # Final by default: the periodic evaluation (a few episodes) saturates early, and its ties keep the
    # earliest model; on InvertedPendulum at eps 0.03 the final model held the victim to 10 over 20
    # episodes where the "best" one (at a third of the steps) held it to 82.
    which = which or ("final" if (run / "final.zip").exists() else "best")
    if which == "best":
        model_zip, score = run / "best" / "model.zip", run / "best" / "score.json"
        if not model_zip.is_file() or not score.is_file():
            raise FileNotFoundError(f"expected {model_zip} and {score}; use --which final or train longer")
        meta = json.loads(score.read_text())
        norm_file = run / "best" / "obs_norm.json"
    elif _STEP_RE.match(which):
        model_zip = run / "snapshots" / f"{which}.zip"
        if not model_zip.is_file():
            have = ", ".join(w for w, *_ in run_models(run)) or "none"
            raise FileNotFoundError(f"expected {model_zip}; the run's models: {have}")
        meta = {"timesteps": int(which[len("step-"):]), "wall_s": _progress_wall(run, int(which[len("step-"):]))}
        norm_file = run / "snapshots" / f"{which}_obs_norm.json"
    elif which == "final":
        model_zip, final = run / "final.zip", run / "final.json"
        if not model_zip.is_file() or not final.is_file():
            raise FileNotFoundError(f"expected {model_zip} and {final}: the run has not finished; use --which best")
        meta = json.loads(final.read_text())
        norm_file = run / "final_obs_norm.json"
    else:
        raise ValueError(f"which must be 'best', 'final' or 'step-STEPS' (a snapshot), got {which!r}")
    norm = json.loads(norm_file.read_text()) if norm_file.is_file() else None
    return which, model_zip, int(meta["timesteps"]), float(meta["wall_s"]), norm


_STEP_RE = re.compile(r"^step-[0-9]+$")


def _progress_wall(run: Path, steps: int) -> float:
    """The wall seconds ``RUN/progress.csv`` records at the evaluation of ``steps`` (or the last one before)."""
    wall = 0.0
    path = run / "progress.csv"
    if path.is_file():
        for row in csv.reader(path.read_text().splitlines()):
            if row and int(row[0]) <= steps:
                wall = float(row[1])
    return wall


def run_models(run: str | os.PathLike[str]) -> list[tuple[str, int, Path, dict[str, Any] | None]]:
    """``(which, timesteps, model zip, normalisation stats)`` of every snapshot of a run, by step, then its final
    model where no snapshot holds that step."""
    run = Path(run)
    out = []
    for path in (run / "snapshots").glob("step-*.zip"):
        if _STEP_RE.match(path.stem):
            norm_file = path.with_name(f"{path.stem}_obs_norm.json")
            out.append((path.stem, int(path.stem[len("step-"):]), path,
                        json.loads(norm_file.read_text()) if norm_file.is_file() else None))
    out.sort(key=lambda m: m[1])
    final, final_json = run / "final.zip", run / "final.json"
    if final.is_file() and final_json.is_file():
        steps = int(json.loads(final_json.read_text())["timesteps"])
        norm_file = run / "final_obs_norm.json"
        if steps not in {m[1] for m in out}:
            out.append(("final", steps, final, json.loads(norm_file.read_text()) if norm_file.is_file() else None))
    return out


def _card_core(cfg: RoleTrainConfig, name: str, spaces: Any, norm: Mapping[str, Any] | None) -> dict[str, Any]:
    """What the safe loader needs of a card: format, role, task, method, history, action bounds and the
    baked-in observation normalisation."""
    card: dict[str, Any] = {
        "format": _CARD_FORMAT[cfg.role],
        "name": name,
        "role": cfg.role,
        "task": cfg.task,
        "algo": "ppo",
        **({"method": cfg.method} if cfg.role == "attacker" else {}),
        "history": cfg.history,
        "action_low": [-1.0] * spaces.act_shape[0],
        "action_high": [1.0] * spaces.act_shape[0],
    }
    if norm is not None:
        card.update({k: norm[k] for k in ("obs_mean", "obs_var", "clip_obs", "obs_epsilon")})
    return card


def load_run_model(cfg: RoleTrainConfig, model_zip: str | os.PathLike[str], norm: Mapping[str, Any] | None,
                   folder: str | os.PathLike[str], sampled: bool = False) -> Any:
    """The attacker a run's model zip plays, loaded as a shipped one is (slimmed zip and card written to
    ``folder``, then ``make_attacker('learned:...')``: nothing is unpickled). ``sampled``: it samples from the
    policy's Gaussian (its ``log_std``), each row from its own seeded generator, instead of acting on the mean."""
    from osrl_arena.artifacts import file_sha256
    from osrl_arena.attacks.registry import make_attacker
    from osrl_arena.victims import sb3

    if cfg.role != "attacker" or cfg.method != "rl":
        raise ValueError(f"load_run_model plays rl attackers; this run is a {cfg.role} run of method {cfg.method!r}")
    original = sb3.read_artifact(Path(model_zip))
    slim = sb3.slim_zip(original)
    folder = Path(folder)
    stem = f"candidate-{file_sha256(model_zip)[:16]}"
    zip_path = folder / f"{stem}.zip"
    zip_path.write_bytes(slim)
    art = sb3.read_artifact(zip_path, slim)
    card = {**_card_core(cfg, stem, sb3.artifact_spaces(art), norm), "sha256": art.sha256}
    (folder / f"{stem}.json").write_text(json.dumps(card, allow_nan=False))
    victim, _, _ = _agents(cfg)
    agent = make_attacker(f"learned:{zip_path}", victim)
    if sampled:
        from osrl_arena.attacks.learned import policy_std

        agent.noise_std = policy_std(zip_path)
    return agent


def ship_role(
    run: str | os.PathLike[str],
    name: str,
    *,
    which: str | None = None,
    episodes: int = 20,
    policies: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    notes: str = "",
    verify_with_sb3: bool = True,
    act: str = "mean",
) -> Path:
    """Ship a run's attacker or shield as ``POLICIES/NAME.zip`` (slimmed SB3 zip) plus its card ``NAME.json``.

    An attacker's card holds the victim's return over episodes seeded ``0 .. episodes-1`` under the shipped
    attacker (loaded back through ``make_attacker('learned:...')``, as a tournament does), without attack,
    and under uniform noise at the same eps, attack rate and schedule, against the run's shield. A shield's
    holds the victim's return behind the shipped shield (loaded back through ``make_shield('learned:...')``)
    and behind ``passthrough``, each under the run's attacker and without attack, over the same episodes.

    Args:
        run: a ``train-attacker`` or ``train-shield`` run folder.
        name: the policy's name, ``[A-Za-z0-9][A-Za-z0-9._-]*``; ``attacker-<victim>-...`` or
            ``shield-<victim>-...`` by convention.
        which: ``final`` (default, when the run has finished) or ``best`` (best periodic victim return).
        episodes: evaluation episodes for the card.
        policies: destination folder (default :func:`osrl_arena.victims.sb3.policies_dir`).
        overwrite: replace a policy of the same name.
        notes: free text for the card.
        verify_with_sb3: check the rebuilt policy acts as SB3's own PPO policy holding the same weights.
        act: an attacker's ``act`` on its card: ``mean`` (act on the policy's mean) or ``sample`` (sample from its
            Gaussian, each row from its own seeded generator: :data:`osrl_arena.attacks.learned.ACTS`).

    Returns:
        the path of the card.
    """
    from osrl_arena.agents import NoAttack
    from osrl_arena.attacks.registry import make_attacker
    from osrl_arena.errors import ArtifactError
    from osrl_arena.rows import numerics_fingerprint
    from osrl_arena.shields.presets import make_shield, shield_sha256
    from osrl_arena.victims import sb3

    run = Path(run)
    cfg_file = run / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"expected {cfg_file} (a run folder of train-attacker or train-shield), but there is none")
    if not sb3.NAME_RE.match(name):
        raise ValueError(f"name must match {sb3.NAME_RE.pattern} (e.g. attacker-ddpg-hopper), got {name!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    config = json.loads(cfg_file.read_text())
    cfg = RoleTrainConfig(**config)
    which, model_zip, timesteps, wall_s, norm = _shipped_model(run, which)
    folder = sb3.policies_dir() if policies is None else Path(policies)
    zip_out, card_out = folder / f"{name}.zip", folder / f"{name}.json"
    if not overwrite and (zip_out.exists() or card_out.exists()):
        raise ArtifactError(f"{name} is already shipped in {folder}; pick another name or pass overwrite")

    victim, shield, attacker = _agents(cfg)
    original = sb3.read_artifact(model_zip)
    slim = sb3.slim_zip(original)
    art = sb3.read_artifact(zip_out, slim)
    spaces = sb3.artifact_spaces(art)
    card = _card_core(cfg, name, spaces, norm)
    if cfg.role == "attacker":
        if act not in ACTS:
            raise ValueError(f"act must be one of {', '.join(ACTS)}, got {act!r}")
        card["act"] = act
    built = sb3.build_policy(art, card, None, None)
    # What the policy was trained against: an attacker's shield, a shield's attacker (with its files' hashes).
    against = (
        {"shield": getattr(shield, "name", cfg.shield), "shield_sha256": shield_sha256(shield)}
        if cfg.role == "attacker" else {"attacker": cfg.attacker, "attacker_sha256": _attacker_sha256(cfg.attacker)}
    )
    card.update(
        {
            "activation": built.activation,
            "net_arch": sb3.compact_arch(built.net_arch),
            "victim": victim.name,
            "victim_sha256": victim.sha256,
            **against,
            **({"paad_steps": cfg.paad_steps} if cfg.method == "paad" else {}),
            "eps": cfg.eps,
            "eps_unit": cfg.eps_unit,
            "attack_rate": cfg.attack_rate,
            "schedule": cfg.schedule,
            "max_episode_steps": cfg.max_episode_steps,
            "hyperparameters": config,
            "timesteps": timesteps,
            "shipped_model": which,
            "seed": cfg.seed,
            "wall_time_s": wall_s,
            "command": train_command(config, run),
            "obs_shape": list(spaces.obs_shape),
            "action_shape": list(spaces.act_shape),
            "sha256": art.sha256,
            "zip_bytes": len(slim),
            "versions": sb3.card_versions(),
            # The floating point the card's episodes were measured with: a chaotic task replays them only there.
            "numerics": numerics_fingerprint(),
            "sb3_artifact_version": original.entries.get("_stable_baselines3_version", b"?").decode(errors="replace"),
            "source": str(model_zip),
            "notes": notes,
        }
    )
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        # Loaded back exactly as a user would (card + zip, sha256 checked), before anything is shipped.
        tmp_zip, tmp_card = Path(tmp) / f"{name}.zip", Path(tmp) / f"{name}.json"
        tmp_zip.write_bytes(slim)
        tmp_card.write_text(json.dumps(card, allow_nan=False))
        if cfg.role == "attacker":
            learned_agent = make_attacker(f"learned:{tmp_zip}", victim)
            if verify_with_sb3:
                _verify_with_sb3(tmp_zip, learned_agent, cfg, norm)
            learned = victim_returns(learned_agent, victim, shield, cfg, episodes)
        else:
            learned_agent = make_shield(f"learned:{tmp_zip}", victim.name)
            if verify_with_sb3:
                _verify_with_sb3(tmp_zip, learned_agent, cfg, norm)
            learned = victim_returns(attacker, victim, learned_agent, cfg, episodes)
            learned_clean = victim_returns(NoAttack(), victim, make_shield(f"learned:{tmp_zip}", victim.name), cfg, episodes)
    ev: dict[str, Any] = {"episodes": episodes, "seeds": list(range(episodes)), "learned": _summary(learned)}
    if cfg.role == "attacker":
        uniform = victim_returns(make_attacker("uniform"), victim, shield, cfg, episodes)
        ev.update(clean=_summary(victim_returns(NoAttack(), victim, shield, cfg, episodes)), uniform=_summary(uniform),
                  beats_uniform=bool(learned.mean() < uniform.mean()))
    else:
        passthrough = victim_returns(attacker, victim, shield, cfg, episodes)
        ev.update(passthrough=_summary(passthrough), learned_clean=_summary(learned_clean),
                  passthrough_clean=_summary(victim_returns(NoAttack(), victim, shield, cfg, episodes)),
                  beats_passthrough=bool(learned.mean() > passthrough.mean()))
    card["evaluation"] = ev
    text = json.dumps(card, indent=1, allow_nan=False) + "\n"
    from osrl_arena.artifacts import write_atomically

    write_atomically(((zip_out, slim), (card_out, text.encode())))
    return card_out


__all__ = [
    "RoleTrainConfig",
    "evaluate_in_batch_role_env",
    "evaluate_in_role_env",
    "load_run_model",
    "make_batch_role_env",
    "make_role_env",
    "make_vec_env",
    "resolve_config",
    "run_models",
    "ship_role",
    "train_role",
    "train_command",
    "victim_returns",
]
