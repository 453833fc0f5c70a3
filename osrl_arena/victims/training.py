"""Training victims with stable-baselines3: DDPG, TD3, SAC and SA-DDPG, resumable without unpickling.

A run lives in one folder::

    RUN/checkpoint/state-STEPS.pt   policy, target nets, optimisers (Adam moments) and counters: tensors only
    RUN/checkpoint/replay-STEPS.npz the replay buffer's filled arrays with pos and full (tens of MB)
    RUN/checkpoint/meta.json        written last: format, timesteps, wall seconds (the checkpoint is what it names)
    RUN/checkpoint/model.zip        the SB3 zip of the same step, for scripts/watch_checkpoints.py and
                                    ship-victim; the resume never reads it
    RUN/best/model.zip              the model with the best periodic evaluation so far
    RUN/progress.csv                one line per evaluation: timesteps, wall seconds, mean and std return
    RUN/tb/                         TensorBoard logs

(None of it is committed: ``.gitignore`` excludes ``runs/**/checkpoint/``.) Running the same command again
resumes from ``RUN/checkpoint`` through :mod:`osrl_arena.checkpoints`: a fresh model is built from the run's
config and the tensors are loaded into it (``torch.load(weights_only=True)``, ``np.load(allow_pickle=False)``):
nothing is unpickled. If the replay file is missing, training resumes from the model with an empty buffer,
which SB3 refills for ``learning_starts`` steps before updating again. A checkpoint of the older pickle-based
format (``model.zip`` resumed with SB3's ``load``, ``replay.pkl``) is refused in one line: use a new ``--run``
folder, or delete ``RUN/checkpoint`` to train that run again from step 0.

What a resume restores exactly: the weights, the Adam moments and step counts, SAC's entropy coefficient, the
replay buffer, the step/update/episode counters and SA-DDPG's cached feature stds. What it does not: the
episode in progress at the checkpoint (the resumed run starts a fresh episode, as SB3's own resume did) and the
random streams, which are reseeded from ``seed + timesteps``. A resumed run is therefore deterministic (the
same checkpoint resumes to the same weights), but not bit-identical to an uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from osrl_arena.agents import BaseAgent
from osrl_arena.env.batch import natural_returns
from osrl_arena.env.tasks import get_task

ALGORITHMS = ("ddpg", "sa-ddpg", "td3", "sa-td3", "sac")
STATE_ADVERSARIAL = ("sa-ddpg", "sa-td3")
"""The algorithms trained with SA-DDPG's smoothness regulariser (on DDPG's or TD3's actor update)."""


class _StateAdversarial:
    """The state-adversarial smoothness regulariser of SA-DDPG (Zhang et al. 2020, eq. 7), for SB3's TD3 family.

    Mixed into SB3's ``DDPG`` (SA-DDPG) or ``TD3`` (SA-TD3, the same regulariser on TD3's delayed actor
    update). The actor loss gains ``kappa * max_{||delta||_inf <= eps} ||pi(s + delta) - pi(s)||^2``, the inner max
    solved by ``pgd_steps`` steps of projected signed-gradient ascent from a uniform random start. eps ramps
    linearly from 0 to ``sa_eps`` over the first ``ramp_fraction`` of training, as SA-DDPG does.

    Rather than copy SB3's training step, this wraps the two places where the regulariser enters: the
    replay buffer's ``sample`` (to see the batch the actor is updated on) and the actor optimiser's
    ``step`` (to add the regulariser's gradient to the actor's before the step).
    """

    def __init__(
        self,
        *args: Any,
        sa_eps: float = 0.1,
        kappa: float = 1.0,
        pgd_steps: int = 5,
        ramp_fraction: float = 0.5,
        total_for_ramp: int = 1_000_000,
        sa_eps_unit: str = "raw",
        **kwargs: Any,
    ) -> None:
        if sa_eps_unit not in ("raw", "std"):
            raise ValueError(f"sa_eps_unit must be 'raw' or 'std', got {sa_eps_unit!r}")
        # "std": eps in units of each feature's standard deviation over the replay buffer, as SA-DDPG's
        # code perturbs normalised states; "raw": the task's own units (the OSRL paper's Definition 1).
        self.sa_eps_unit = sa_eps_unit
        self._obs_std: th.Tensor | None = None
        if sa_eps <= 0:
            raise ValueError(f"sa_eps must be > 0, got {sa_eps}")
        if kappa < 0:
            raise ValueError(f"kappa must be >= 0, got {kappa}")
        self.sa_eps = float(sa_eps)
        self.kappa = float(kappa)
        self.pgd_steps = int(pgd_steps)
        self.ramp_fraction = float(ramp_fraction)
        self.total_for_ramp = int(total_for_ramp)
        super().__init__(*args, **kwargs)

    def current_eps(self) -> float:
        ramp = max(1.0, self.ramp_fraction * self.total_for_ramp)
        return self.sa_eps * min(1.0, self.num_timesteps / ramp)

    def feature_eps(self) -> th.Tensor | float:
        """The current eps per feature (raw units)."""
        eps = self.current_eps()
        if self.sa_eps_unit == "raw":
            return eps
        if self._obs_std is None or self._n_updates % 1000 == 0:
            buf = self.replay_buffer
            n = buf.buffer_size if buf.full else buf.pos
            self._obs_std = th.as_tensor(buf.observations[:n].reshape(n * buf.n_envs, -1).std(axis=0), dtype=th.float32)
        return eps * self._obs_std

    def smoothness_loss(self, obs: th.Tensor) -> th.Tensor:
        """kappa * mean over the batch of max_delta ||pi(s + delta) - pi(s)||^2 (PGD inner max)."""
        eps = self.feature_eps()
        with th.no_grad():
            clean = self.actor(obs)
        delta = (th.rand_like(obs) * 2 - 1) * eps
        step = 2.5 * eps / max(1, self.pgd_steps)
        for _ in range(self.pgd_steps):
            delta.requires_grad_(True)
            dev = (self.actor(obs + delta) - clean).pow(2).sum()
            (grad,) = th.autograd.grad(dev, delta)
            delta = th.maximum(th.minimum(delta.detach() + step * grad.sign(), th.as_tensor(eps)), -th.as_tensor(eps))
        return self.kappa * (self.actor(obs + delta.detach()) - self.actor(obs)).pow(2).sum(dim=1).mean()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        buffer = self.replay_buffer
        optimizer = self.actor.optimizer
        original_sample, original_step = buffer.sample, optimizer.step
        last: dict[str, th.Tensor] = {}

        def sample(*args: Any, **kwargs: Any):
            data = original_sample(*args, **kwargs)
            last["obs"] = data.observations
            return data

        def step(*args: Any, **kwargs: Any):
            if self.kappa > 0 and self.current_eps() > 0:
                reg = self.smoothness_loss(last["obs"])
                reg.backward()
                self.logger.record_mean("train/sa_reg", reg.item())
            return original_step(*args, **kwargs)

        saved = {obj: obj.__dict__.get(name) for obj, name in ((buffer, "sample"), (optimizer, "step"))}
        buffer.sample, optimizer.step = sample, step  # type: ignore[method-assign]
        try:
            super().train(gradient_steps, batch_size)
        finally:
            for obj, name in ((buffer, "sample"), (optimizer, "step")):
                if saved[obj] is None:
                    delattr(obj, name)  # back to the class method
                else:
                    setattr(obj, name, saved[obj])
        self.logger.record("train/sa_eps", self.current_eps())


class SADDPG(_StateAdversarial, DDPG):
    """DDPG with SA-DDPG's smoothness regulariser (see ``_StateAdversarial``)."""


class SATD3(_StateAdversarial, TD3):
    """TD3 with SA-DDPG's smoothness regulariser, applied at each of TD3's (delayed) actor updates."""


@dataclass
class VictimTrainConfig:
    """What a victim training run needs; saved next to the run as ``config.json``."""

    task: str
    algo: str = "ddpg"
    timesteps: int = 100_000
    seed: int = 0
    net_arch: list[int] = field(default_factory=lambda: [256, 256])
    batch_size: int = 256
    learning_rate: float = 1e-3
    learning_starts: int = 10_000
    action_noise: float = 0.1
    buffer_size: int = 1_000_000
    checkpoint_every: int = 20_000
    eval_every: int = 10_000
    eval_episodes: int = 5
    torch_threads: int = 1
    # SA-DDPG only.
    sa_eps: float | None = None
    sa_eps_unit: str = "raw"
    kappa: float = 1.0
    pgd_steps: int = 5
    # Start from a shipped victim's weights (actor, critic and their targets) instead of at random. The
    # replay buffer and Adam's moments start empty (shipped zips carry neither): on Hopper that alone
    # wrecks a 2,600-3,200 policy within a few thousand updates (experiments/probe_finetune.py).
    init_from: str | None = None

    def __post_init__(self) -> None:
        get_task(self.task)
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}")
        if self.timesteps <= 0:
            raise ValueError(f"timesteps must be > 0, got {self.timesteps}")
        if self.algo in STATE_ADVERSARIAL and self.sa_eps is None:
            self.sa_eps = get_task(self.task).small_eps


def _make_model(cfg: VictimTrainConfig, env: gym.Env, tb: str, buffer_size: int | None = None) -> Any:
    """A fresh model of ``cfg`` (``buffer_size``: a resumed run's, kept when ``timesteps`` was extended)."""
    n_act = env.action_space.shape[0]
    common = dict(
        policy="MlpPolicy",
        env=env,
        learning_rate=cfg.learning_rate,
        buffer_size=buffer_size or min(cfg.buffer_size, cfg.timesteps),
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        policy_kwargs=dict(net_arch=list(cfg.net_arch)),
        seed=cfg.seed,
        tensorboard_log=tb,
        verbose=0,
        device="cpu",
    )
    noise = NormalActionNoise(np.zeros(n_act), cfg.action_noise * np.ones(n_act))
    if cfg.algo == "ddpg":
        return DDPG(action_noise=noise, **common)
    if cfg.algo == "td3":
        return TD3(action_noise=noise, **common)
    if cfg.algo == "sac":
        return SAC(**common)
    return {"sa-ddpg": SADDPG, "sa-td3": SATD3}[cfg.algo](
        action_noise=noise,
        sa_eps=float(cfg.sa_eps),  # type: ignore[arg-type]
        sa_eps_unit=cfg.sa_eps_unit,
        kappa=cfg.kappa,
        pgd_steps=cfg.pgd_steps,
        total_for_ramp=cfg.timesteps,
        **common,
    )


def _init_weights(model: Any, cfg: VictimTrainConfig) -> None:
    """Load ``cfg.init_from``'s policy weights (targets included) into a fresh ``model``; sha256-checked, never unpickled."""
    from osrl_arena.victims.sb3 import policy_state

    state = policy_state(str(cfg.init_from), cfg.task)
    try:
        model.policy.load_state_dict(state)
    except RuntimeError as err:
        first = str(err).splitlines()[0]
        raise ValueError(
            f"--init-from {cfg.init_from}: its weights do not fit a {cfg.algo} policy with net_arch "
            f"{cfg.net_arch} ({first}); pass the algorithm family and --net-arch it was trained with"
        ) from err


_LEGACY_REMEDY = "use a new --run folder, or delete {ck} to train this run again from step 0"


def _resume_model(cfg: VictimTrainConfig, ck: Path, meta: dict[str, Any], env: gym.Env, tb: str) -> Any:
    """A fresh model of ``cfg`` with the state of checkpoint ``ck`` (tensors and arrays only: never unpickled)."""
    from osrl_arena import checkpoints

    steps = int(meta["timesteps"])
    remedy = _LEGACY_REMEDY.format(ck=ck)
    state = checkpoints.load_state(checkpoints.state_path(ck, steps), remedy)
    model = _make_model(cfg, env, tb, buffer_size=int(state["buffer_size"]) or None)
    checkpoints.restore_state(model, state, str(checkpoints.state_path(ck, steps)), remedy)
    obs_std = state["extra"].get("obs_std")
    if cfg.algo in STATE_ADVERSARIAL and obs_std is not None:
        model._obs_std = obs_std.to(th.float32)
    replay = checkpoints.replay_path(ck, steps)
    if replay.is_file():
        checkpoints.load_replay(model.replay_buffer, replay, remedy)
    else:
        print(f"resuming {ck.parent} without its replay buffer: refilling it first", file=sys.stderr)
        model.learning_starts = model.num_timesteps + cfg.learning_starts
    # The episode in progress is not restored: the resumed run starts fresh ones, seeded by the step alone.
    model.set_random_seed(cfg.seed + model.num_timesteps)
    return model


class _TrainingPolicy(BaseAgent):
    """The SB3 model being trained, as the arena's victim (deterministic ``predict`` on the batch)."""

    role = "victim"
    name = "training-policy"

    def __init__(self, model: Any) -> None:
        super().__init__()
        self.model = model

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.predict(np.asarray(obs, dtype=np.float32), deterministic=True)[0], dtype=np.float64)


def evaluate_policy_returns(model: Any, task: str, episodes: int, seed: int) -> np.ndarray:
    """Deterministic returns of ``model`` over ``episodes`` clean episodes, the ``i``-th started as
    ``gymnasium.make(task).reset(seed=seed + i)`` (:func:`osrl_arena.env.batch.natural_returns`)."""
    return natural_returns(_TrainingPolicy(model), task, episodes, seed)


class _Progress(BaseCallback):
    def __init__(self, cfg: VictimTrainConfig, run: Path, start_wall: float) -> None:
        super().__init__()
        self.cfg, self.run, self.start_wall = cfg, run, start_wall
        self.session_start = time.time()
        self.session_steps0 = 0
        self.best = -np.inf
        best_file = run / "best" / "score.json"
        if best_file.exists():
            self.best = json.loads(best_file.read_text())["mean"]

    def _on_training_start(self) -> None:
        self.session_steps0 = self.num_timesteps

    def _wall(self) -> float:
        return self.start_wall + (time.time() - self.session_start)

    def _on_step(self) -> bool:
        t = self.num_timesteps
        if t % self.cfg.checkpoint_every == 0:
            self.save_checkpoint()
        if t % self.cfg.eval_every == 0:
            returns = evaluate_policy_returns(self.model, self.cfg.task, self.cfg.eval_episodes, seed=10_000)
            rate = (t - self.session_steps0) / max(1e-9, time.time() - self.session_start)
            eta = (self.cfg.timesteps - t) / max(rate, 1e-9)
            with open(self.run / "progress.csv", "a", newline="") as fh:
                csv.writer(fh).writerow([t, round(self._wall(), 1), round(returns.mean(), 2), round(returns.std(), 2)])
            self.logger.record("eval/mean_return", returns.mean())
            improved = returns.mean() > self.best
            if improved:
                self.best = float(returns.mean())
                (self.run / "best").mkdir(exist_ok=True)
                self.model.save(self.run / "best" / "model.zip")
                (self.run / "best" / "score.json").write_text(
                    json.dumps({"timesteps": t, "mean": self.best, "std": float(returns.std())})
                )
            print(
                f"[{self.cfg.algo} {self.cfg.task} s{self.cfg.seed}] {t}/{self.cfg.timesteps} steps "
                f"return {returns.mean():.1f} ± {returns.std():.1f}{' (best)' if improved else ''} "
                f"| {rate:.0f} steps/s, ETA {eta / 60:.0f} min",
                flush=True,
            )
        return True

    def save_checkpoint(self) -> None:
        from osrl_arena import checkpoints

        ck = self.run / "checkpoint"
        ck.mkdir(parents=True, exist_ok=True)
        t = self.num_timesteps
        # Each file to a temporary name, then renamed; meta.json (naming the step) last, and the previous
        # step's files removed after it: a kill at any moment leaves one complete checkpoint.
        obs_std = getattr(self.model, "_obs_std", None)
        checkpoints.save_state(self.model, checkpoints.state_path(ck, t), {} if obs_std is None else {"obs_std": obs_std})
        checkpoints.save_replay(self.model.replay_buffer, checkpoints.replay_path(ck, t))
        self.model.save(ck / "model.tmp.zip")  # for scripts/watch_checkpoints.py; never read by the resume
        os.replace(ck / "model.tmp.zip", ck / "model.zip")
        meta = {"format": checkpoints.FORMAT, "timesteps": t, "wall_s": self._wall()}
        (ck / "meta.tmp.json").write_text(json.dumps(meta))
        os.replace(ck / "meta.tmp.json", ck / "meta.json")
        checkpoints.remove_other_steps(ck, t)


def checkpoint_steps(run: Path) -> int | None:
    """The step count of ``run``'s last complete checkpoint (``RUN/checkpoint/meta.json``), or None if none."""
    try:
        return int(json.loads((run / "checkpoint" / "meta.json").read_text())["timesteps"])
    except (OSError, ValueError, KeyError):
        return None


def train_victim(cfg: VictimTrainConfig, run: Path) -> Path:
    """Train (or resume) a victim in folder ``run``; return the path of the final model."""
    th.set_num_threads(cfg.torch_threads)
    run.mkdir(parents=True, exist_ok=True)
    cfg_file = run / "config.json"
    if cfg_file.exists():
        saved = json.loads(cfg_file.read_text())
        # A run made before a field existed ran with that field's default.
        defaults = {f.name: f.default for f in fields(VictimTrainConfig) if f.default is not MISSING}
        saved = {**{k: v for k, v in defaults.items() if k not in saved}, **saved}
        # A run may be extended (more timesteps) or checkpointed differently; anything else is another run.
        free = ("timesteps", "checkpoint_every", "eval_every")
        if {k: v for k, v in saved.items() if k not in free} != {
            k: v for k, v in asdict(cfg).items() if k not in free
        }:
            raise ValueError(
                f"{run} holds a run with another config ({saved}); use a new --run folder or delete it"
            )
    from osrl_arena import checkpoints

    ck = run / "checkpoint"
    # ArtifactError for an old pickle-based checkpoint, before anything is written to the run.
    meta = checkpoints.find_checkpoint(ck, _LEGACY_REMEDY.format(ck=ck))
    cfg_file.write_text(json.dumps(asdict(cfg), indent=1))
    env = gym.make(cfg.task)
    start_wall = 0.0
    if meta is not None:
        # A fresh model of cfg (total_for_ramp = the possibly extended timesteps) with the checkpoint's state.
        model = _resume_model(cfg, ck, meta, env, str(run / "tb"))
        start_wall = float(meta["wall_s"])
        print(f"resuming {run} at {model.num_timesteps} steps", flush=True)
    else:
        model = _make_model(cfg, env, str(run / "tb"))
        if cfg.init_from:
            _init_weights(model, cfg)
            print(f"{run}: starting from the weights of {cfg.init_from}", flush=True)
    remaining = cfg.timesteps - model.num_timesteps
    progress = _Progress(cfg, run, start_wall)
    if remaining > 0:
        model.learn(remaining, callback=progress, reset_num_timesteps=False, tb_log_name="run")
        progress.save_checkpoint()
    final = run / "final.zip"
    model.save(final)
    (run / "final.json").write_text(
        json.dumps({"timesteps": model.num_timesteps, "wall_s": progress._wall()})
    )
    return final
