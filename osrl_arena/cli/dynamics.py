"""``osrl-arena train-dynamics``: fit the OSRL shield's transition models for a victim.

    osrl-arena train-dynamics --victim ddpg-hopper-s0 --kind all --episodes 100 --seed 0

writes ``policies/dyn-<victim>-<kind>.pt`` + ``.json`` for each kind. Killed, the same command resumes: its
run folder (``--run``, default ``runs/dynamics/<victim>-seed<seed>``) keeps what is done.

The pipeline (:func:`train_dynamics`): collect, split, fit, evaluate, calibrate, write artifact + card, for
one victim.

Checkpoints, in ``RUN/``: ``config.json`` (a run of other settings is refused), and in ``RUN/checkpoint/`` the
collected data (``data.npz``, read with ``allow_pickle=False``), and per kind the fit's state after every epoch
(``KIND/fit.pt``: tensors only, :func:`osrl_arena.dynamics.training.fit`), the calibration and each attacker's
detection table (JSON), and ``done.json`` naming the written artifact's sha256. A re-run skips what is done and
continues the fit from its last epoch: the artifacts are bit for bit those of a run never stopped.

One data set (the paper's: victim + random episodes) serves every kind, so ``--kind all`` compares the
models on the same test episodes. For each kind the card records: data sizes, the exact command, 1-step
and 10-step open-loop RMSE (per feature and overall) on held-out test episodes, the calibrated beta (1%
clean closed-loop FPR, linf), and detection TPR/FPR at the task's three paper eps under uniform noise and
FGSM (:func:`detection_attackers`).

It sits in the top layer because it uses every layer below: victims and dynamics to collect and fit,
shields to calibrate, attacks for the detection table.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from osrl_arena.artifacts import package_versions, write_atomically
from osrl_arena.dynamics.artifact import artifact_stem, policies_dir, read_card, save_dynamics, update_card
from osrl_arena.dynamics.data import Transitions, paper_dataset, split_episodes
from osrl_arena.dynamics.evaluation import rmse
from osrl_arena.dynamics.models import KINDS, DynamicsModel
from osrl_arena.dynamics.training import FitConfig, fit
from osrl_arena.env.tasks import TASKS, get_task
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.victims.builtin import resolve_victim


@dataclass(frozen=True)
class TrainDynamicsConfig:
    """What ``train-dynamics`` does (every field is a command-line option).

    Attributes:
        victim: victim name for :func:`osrl_arena.victims.resolve_victim`: a shipped name, an SB3 zip, or
            ``random-<task>`` / ``constant-<task>`` (built-in victims, e.g. ``random-InvertedPendulum-v5``).
        kind: ``linear``, ``mlp``, ``ensemble``, ``multistep`` or ``all``.
        episodes: victim episodes (the paper: 100).
        random_episodes: random-policy episodes (default: as many as ``episodes``).
        seed: seeds collection, split, training and calibration.
        task: the victim's task, only if the victim does not tell (no ``task`` attribute).
        out: artifact folder (default ``$OSRL_ARENA_POLICIES`` or ``policies/``).
        max_epochs / patience / hidden / members / horizon: see :class:`FitConfig`.
        calibration_episodes: clean closed-loop episodes for the calibrated beta.
        detection_episodes: episodes per eps for the detection TPR/FPR.
        target_fpr: clean false-positive rate of the calibrated beta.
        max_episode_steps: shorten episodes (smoke tests only).
        run_dir: the run folder of checkpoints (:func:`train_dynamics`); None: no checkpoints (the command
            line's default is :func:`default_run_dir`).
    """

    victim: str
    kind: str = "all"
    episodes: int = 100
    random_episodes: int | None = None
    seed: int = 0
    task: str | None = None
    out: str | None = None
    max_epochs: int = 100
    patience: int = 10
    hidden: tuple[int, ...] = (256, 256)
    members: int = 5
    horizon: int = 10
    calibration_episodes: int = 20
    detection_episodes: int = 10
    target_fpr: float = 0.01
    max_episode_steps: int | None = None
    run_dir: str | None = field(default=None, compare=False)
    command: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.kind not in (*KINDS, "all"):
            raise ConfigError(f"kind must be one of {', '.join(KINDS)} or all, got {self.kind!r}")
        if self.episodes < 1 or (self.random_episodes is not None and self.random_episodes < 0):
            raise ConfigError(f"episodes must be >= 1 and random_episodes >= 0, got {self.episodes}, {self.random_episodes}")
        if self.calibration_episodes < 1 or self.detection_episodes < 1:
            raise ConfigError("calibration_episodes and detection_episodes must be >= 1")
        if not 0.0 < self.target_fpr < 1.0:
            raise ConfigError(f"target_fpr must be in (0, 1), got {self.target_fpr}")
        steps = self.max_episode_steps
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
            raise ConfigError(
                f"max_episode_steps must be a whole number >= 1 (an int), got {steps!r}; pass e.g. 100, or "
                "leave it out for the task's own limit"
            )

    @property
    def kinds(self) -> tuple[str, ...]:
        return KINDS if self.kind == "all" else (self.kind,)

    def fit_config(self) -> FitConfig:
        return FitConfig(hidden=self.hidden, max_epochs=self.max_epochs, patience=self.patience,
                         members=self.members, horizon=self.horizon)

    def settings(self) -> dict[str, Any]:
        """The fields that make the run what it is (not where it is kept, nor the command that started it)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()
                if k not in ("command", "run_dir")}


def default_run_dir(victim: str, seed: int) -> Path:
    """``runs/dynamics/<victim>-seed<seed>`` (a victim given as a path: its file's stem)."""
    return Path("runs") / "dynamics" / f"{Path(victim).stem if victim.endswith('.zip') else victim}-seed{seed}"


class _Run:
    """The checkpoints of one train-dynamics run in ``folder`` (see the module's docstring); None: none kept."""

    def __init__(self, folder: Path | None, cfg: TrainDynamicsConfig) -> None:
        self.folder = folder
        self.ck = None if folder is None else folder / "checkpoint"
        self.remedy = f"delete {folder} (or pass another --run) to train from the start"
        if folder is None:
            return
        cfg_file = folder / "config.json"
        mine = json.loads(json.dumps(cfg.settings()))
        if cfg_file.is_file():
            try:
                saved = json.loads(cfg_file.read_text())
            except ValueError as err:
                raise ArtifactError(f"{cfg_file} is not valid JSON ({err}); {self.remedy}") from err
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            if diff:
                shown = ", ".join(f"{k}: {saved.get(k)!r} -> {mine.get(k)!r}" for k in diff)
                raise ConfigError(f"{folder} holds a train-dynamics run with other settings ({shown}); pass another "
                                  f"--run folder, or delete {folder} to train from the start")
        folder.mkdir(parents=True, exist_ok=True)
        write_atomically([(cfg_file, (json.dumps(mine, indent=1) + "\n").encode())])

    def path(self, *parts: str) -> Path | None:
        return None if self.ck is None else self.ck.joinpath(*parts)

    def read_json(self, *parts: str) -> Any:
        path = self.path(*parts)
        if path is None or not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except ValueError as err:
            raise ArtifactError(f"{path} is not valid JSON ({err}); {self.remedy}") from err

    def write_json(self, value: Any, *parts: str) -> None:
        path = self.path(*parts)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomically([(path, (json.dumps(value, indent=1) + "\n").encode())])

    def data(self, collect: Any) -> tuple[Transitions, bool]:
        """The run's transitions: read back from ``data.npz``, or collected (and saved); whether they were read."""
        path = self.path("data.npz")
        if path is not None and path.is_file():
            try:
                with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
                    return Transitions(**{name: z[name] for name in _TRANSITION_ARRAYS}), True
            except (OSError, ValueError, KeyError, EOFError) as err:
                first = str(err).splitlines()[0] if str(err) else type(err).__name__
                raise ArtifactError(f"{path} is not a readable data file (.npz of arrays, no pickles: {first}); "
                                    f"{self.remedy}") from err
        data = collect()
        if path is not None:
            buf = io.BytesIO()
            arrays = {name: getattr(data, name) for name in _TRANSITION_ARRAYS}
            arrays["source"] = np.asarray(arrays["source"], dtype=str)  # unicode, never an object array
            np.savez(buf, **arrays)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomically([(path, buf.getvalue())])
        return data, False


_TRANSITION_ARRAYS = ("obs", "act", "next_obs", "episode", "initial_obs", "source")


def detection_attackers(victim: Any) -> dict[str, Any]:
    """The attackers of the card's detection table: ``uniform`` and the FGSMs the victim admits.

    FGSM (the paper's attack, Section 3.1) from :func:`osrl_arena.attacks.make_attacker`: ``fgsm-action``
    needs a differentiable actor, ``fgsm-critic`` a critic too; one the victim cannot face is left out.
    """
    from osrl_arena.attacks import make_attacker

    out = {"uniform": make_attacker("uniform")}
    for name in ("fgsm-action", "fgsm-critic"):
        try:
            out[name] = make_attacker(name, victim)
        except ValueError:  # ConfigError: this victim has no differentiable actor / critic
            continue
    return out


def victim_unit(victim: Any) -> np.ndarray | None:
    """The victim card's fixed per-feature scale (``obs_scale``: the paper's eps units), or None."""
    scale = (getattr(victim, "card", None) or {}).get("obs_scale")
    return None if scale is None else np.asarray(scale, dtype=np.float64)


def sim_exactness(model: Any, data: Transitions, unit: np.ndarray | None) -> dict:
    """Where the ``sim`` model is exact on ``data``: its 1-step max |error| (raw and, with ``unit``, in scale
    units) over the transitions whose state the observation determines and over those it does not
    (:meth:`~osrl_arena.dynamics.sim.SimDynamics.inexact`: a clipped velocity, a Reacher angle past its
    range), and how many of each; the second group is reported, not hidden."""
    pred = model.step_numpy(data.obs, data.act)
    err = np.abs(pred - data.next_obs)
    flagged = model.inexact(data.obs)
    u = None if unit is None else np.asarray(unit, dtype=np.float64)

    def group(mask: np.ndarray) -> dict:
        e = err[mask]
        out = {"transitions": int(mask.sum()), "max_abs_error": float(e.max()) if len(e) else None}
        if u is not None and len(e):
            scaled = e[:, u > 0] / u[u > 0]
            out["linf_in_units_mean"] = float(scaled.max(axis=1).mean())
            out["linf_in_units_p99"] = float(np.quantile(scaled.max(axis=1), 0.99))
        return out

    return {
        "exact": group(~flagged), "inexact": group(flagged),
        "inexact_features": [int(i) for i in np.flatnonzero(getattr(model, "clip_features", np.zeros(0, bool)))],
        "clip_bound": float(model.clip_bound),
        "note": "inexact: a velocity at the observation's clip bound (Hopper, Walker2d) or a Reacher joint angle "
                "outside its range (angles known modulo 2 pi); every other transition is exact up to rounding",
    }


def _data_summary(data: Transitions, splits: tuple[Transitions, Transitions, Transitions]) -> dict:
    def count(t: Transitions) -> dict:
        return {"transitions": len(t), "episodes": t.n_episodes,
                **{f"{s}_episodes": int((t.source == s).sum()) for s in sorted(set(data.source.tolist()))}}

    return {"all": count(data), **{name: count(t) for name, t in zip(("train", "val", "test"), splits)}}


def _detection(model: DynamicsModel, victim: Any, task: str, cfg: TrainDynamicsConfig, cal: dict,
               run: _Run | None = None, kind: str = "") -> dict:
    """TPR / clean FPR per attacker, beta rule and paper eps (attack at every step); each attacker's table is
    kept in ``run`` (under ``kind``) and read back from there by a re-run."""
    from osrl_arena.shields.loop import detection_rates
    from osrl_arena.shields.osrl import OSRLShield

    beta_cal, beta_first_cal = np.asarray(cal["beta"]), np.asarray(cal["beta_first"])
    eps_levels = get_task(task).paper_eps if task in TASKS else ()
    unit = victim_unit(victim)
    out: dict[str, Any] = {}
    for attack_name, attacker in detection_attackers(victim).items():
        kept = None if run is None else run.read_json(kind, f"detection-{attack_name}.json")
        if kept is not None:
            out[attack_name] = kept
            continue
        table: dict[str, Any] = {}
        # eps/2 as the osrl-paper preset (v2: the first step at beta_first "init-spread"); calibrated as stored.
        for rule, beta, beta_first in (("eps/2", "eps/2", "init-spread"), ("calibrated", beta_cal, beta_first_cal)):
            shield = OSRLShield(model, beta, "linf", beta_first=beta_first, task=task)
            table[rule] = [
                detection_rates(shield, victim, task, attacker, eps, episodes=cfg.detection_episodes,
                                seed=cfg.seed, max_episode_steps=cfg.max_episode_steps, unit=unit)
                for eps in eps_levels
            ]
        out[attack_name] = table
        if run is not None:
            run.write_json(table, kind, f"detection-{attack_name}.json")
    return out


def train_dynamics(cfg: TrainDynamicsConfig, victim: Any = None, log: Any = print) -> list[Path]:
    """Run the whole pipeline; returns the card paths written. ``victim`` overrides loading by name.

    With ``cfg.run_dir``, every stage is checkpointed there and a re-run resumes (module docstring).

    Raises:
        ConfigError: ``cfg.run_dir`` holds a run of other settings.
        ArtifactError: a checkpoint there cannot be read (the message says what to delete).
    """
    from osrl_arena.shields.loop import calibrate_beta
    from osrl_arena.shields.osrl import OSRLShield
    from osrl_arena.shields.presets import calibration_key

    task = cfg.task
    if victim is None:
        victim, task = resolve_victim(cfg.victim, cfg.task)
    if not task:
        raise ConfigError("task unknown: pass the victim's task")
    out_dir = Path(cfg.out) if cfg.out else policies_dir()
    label = cfg.victim
    if "/" in label or "\\" in label or label.endswith(".zip"):  # a path: name the artifact after the victim
        label = str(getattr(victim, "name", "") or Path(label).stem)
    run = _Run(Path(cfg.run_dir) if cfg.run_dir else None, cfg)
    t0 = time.time()
    data, kept = run.data(lambda: paper_dataset(task, victim, cfg.episodes, cfg.random_episodes, cfg.seed,
                                                max_episode_steps=cfg.max_episode_steps))
    splits = split_episodes(data, seed=cfg.seed)
    train, val, test = splits
    log(f"{'read' if kept else 'collected'} {len(data)} transitions in {data.n_episodes} episodes "
        f"({time.time() - t0:.1f}s)")
    written = []
    for kind in cfg.kinds:
        t1 = time.time()
        stem = artifact_stem(label, kind, out_dir)
        done = run.read_json(kind, "done.json")
        if done is not None and stem.with_suffix(".json").is_file() and read_card(stem).get("sha256") == done["sha256"]:
            log(f"{kind}: done in an earlier run -> {stem}.pt")
            written.append(stem.with_suffix(".json"))
            continue
        fit_file = run.path(kind, "fit.pt")
        resumed = fit_file is not None and fit_file.is_file()
        model, fit_log = fit(kind, train, val, seed=cfg.seed, config=cfg.fit_config(), checkpoint=fit_file, task=task)
        scores = rmse(model, test, horizons=(1, 10), unit=victim_unit(victim))
        extra = {"exactness": sim_exactness(model, test, victim_unit(victim))} if kind == "sim" else {}
        card = {
            "task": task, "victim": label, "victim_source": cfg.victim, "victim_sha256": getattr(victim, "sha256", None),
            "kind": kind, "seed": cfg.seed,
            "command": cfg.command or shlex.join(sys.argv),
            "config": cfg.settings(),
            "fit": {"config": cfg.fit_config().to_dict(), "log": fit_log, "seconds": round(time.time() - t1, 2),
                    **({"resumed": True} if resumed else {})},
            "data": _data_summary(data, splits),
            "rmse_test": scores,
            **extra,
            "versions": package_versions(),
        }
        save_dynamics(model, stem, card)
        cal = run.read_json(kind, "calibration.json")
        if cal is None:
            shield = OSRLShield(model, "eps/2", "linf", task=task)  # calibrate_beta sets the thresholds
            cal = calibrate_beta(shield, victim, task, cfg.target_fpr, episodes=cfg.calibration_episodes,
                                 seed=cfg.seed, max_episode_steps=cfg.max_episode_steps)
            run.write_json(cal, kind, "calibration.json")
        key = calibration_key("linf", "prediction", "mean", cfg.target_fpr)
        detection = _detection(model, victim, task, cfg, cal, run, kind)
        update_card(stem, calibration={key: cal}, detection=detection)
        run.write_json({"sha256": read_card(stem)["sha256"]}, kind, "done.json")
        units = ""
        if "in_units" in scores["h1"]:
            units = (f" (in the card's scale units: 1-step L-inf mean {scores['h1']['in_units']['linf_mean']:.4g}, "
                     f"10-step {scores['h10']['in_units']['linf_mean']:.4g})")
        log(f"{kind}: 1-step RMSE {scores['h1']['overall']:.4g}, 10-step {scores['h10']['overall']:.4g}{units}, "
            f"calibrated beta s={cal['s']:.3g} (clean FPR {cal['achieved_fpr']:.3f}) -> {stem}.pt "
            f"({time.time() - t1:.1f}s)")
        written.append(stem.with_suffix(".json"))
    return written


# Re-measuring a shipped card: check-dynamics.

#: Tolerances of check-dynamics: another BLAS/CPU moves the last bits of a rate or a return.
_RATE_TOL, _RETURN_REL_TOL = 1e-9, 1e-6


def _detection_differences(card: dict, measured: dict) -> list[str]:
    """Where ``measured`` (a detection table) differs from the card's, one line per (attacker, rule, eps)."""
    out = []
    old = card.get("detection") or {}
    for attack in sorted(set(old) | set(measured)):
        for rule in sorted(set(old.get(attack, {})) | set(measured.get(attack, {}))):
            before = {row["eps"]: row for row in old.get(attack, {}).get(rule, [])}
            now = {row["eps"]: row for row in measured.get(attack, {}).get(rule, [])}
            for eps in sorted(set(before) | set(now)):
                a, b = before.get(eps), now.get(eps)
                if a is None or b is None:
                    out.append(f"{attack} {rule} eps {eps:g}: {'not on the card' if a is None else 'not measured'}")
                    continue
                bad = [k for k in ("tpr", "fpr") if abs(a[k] - b[k]) > _RATE_TOL]
                bad += [k for k in ("clean_return", "attacked_return")
                        if abs(a[k] - b[k]) > _RETURN_REL_TOL * max(1.0, abs(a[k]))]
                if bad:
                    out.append(f"{attack} {rule} eps {eps:g}: " + ", ".join(f"{k} {a[k]:.4g} -> {b[k]:.4g}" for k in bad))
    return out


def check_dynamics_card(name: str, update: bool = False, log: Any = print) -> int:
    """Re-measure a shipped dynamics card's calibrated beta and detection table with its own settings.

    Returns 0 when both reproduce (within :data:`_RATE_TOL` on rates and :data:`_RETURN_REL_TOL` relative on
    returns), or when ``update`` rewrote the detection table; 1 when something differs. The card's
    calibration is never rewritten: the calibrated shield presets read it, so changing it changes what a
    shield does. Re-run train-dynamics to make a new one.

    Raises:
        ConfigError: ``update`` with other installed package versions than the card's (its other figures were
            made with those), checked before anything is measured.
    """
    from osrl_arena.cli.victims import print_version_check
    from osrl_arena.dynamics.artifact import load_dynamics
    from osrl_arena.shields.loop import calibrate_beta
    from osrl_arena.shields.osrl import OSRLShield
    from osrl_arena.shields.presets import calibration_key

    path = Path(name) if Path(name).suffix or "/" in name else policies_dir() / name
    model, card = load_dynamics(path)
    differ = print_version_check(card.get("versions"))
    if update and differ:
        raise ConfigError(
            f"--update-card: the installed packages differ from the card's ({'; '.join(differ)}); its other "
            "figures were made with those: install them (constraints.txt) or re-run train-dynamics"
        )
    config = dict(card.get("config") or {})
    config["hidden"] = tuple(config.get("hidden", (256, 256)))
    cfg = TrainDynamicsConfig(**config)
    victim, task = resolve_victim(cfg.victim, card.get("task"))
    key = calibration_key("linf", "prediction", "mean", cfg.target_fpr)
    carded = (card.get("calibration") or {}).get(key)
    if carded is None:
        raise ConfigError(f"{path}: the card has no calibration {key!r} to check; re-run train-dynamics")
    t0 = time.time()
    cal = calibrate_beta(OSRLShield(model, "eps/2", "linf", task=task), victim, task, cfg.target_fpr,
                         episodes=cfg.calibration_episodes, seed=cfg.seed, max_episode_steps=cfg.max_episode_steps)
    cal_same = abs(cal["s"] - carded["s"]) <= _RETURN_REL_TOL * max(1.0, abs(carded["s"]))
    log(f"calibration: s = {cal['s']:.10g} ({'as on the card' if cal_same else 'the card has ' + format(carded['s'], '.10g')}, "
        f"{time.time() - t0:.1f}s)")
    t0 = time.time()
    detection = _detection(model, victim, task, cfg, carded)  # the card's thresholds, as the presets use them
    diffs = _detection_differences(card, detection)
    log(f"detection: {sum(len(r) for t in detection.values() for r in t.values())} entries measured "
        f"({time.time() - t0:.1f}s), {len(diffs)} differ from the card" + (":" if diffs else ""))
    for line in diffs:
        log(f"  {line}")
    if update and diffs:
        update_card(path, detection=detection)
        log(f"card: detection table written to {path.with_suffix('.json')}")
    if not cal_same:
        log("card: its calibration does not reproduce and is kept (the calibrated presets read it); "
            "re-run train-dynamics to make a new one")
    return 0 if cal_same and (update or not diffs) else 1


# The subcommand.

_DESCRIPTION = __doc__.split("\n\nThe pipeline", 1)[0] + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--victim", required=True,
                        help="victim name (osrl_arena.victims.load_victim), or random-<task> / constant-<task>")
    parser.add_argument("--kind", choices=(*KINDS, "all"), default="all", help="model kind (default: all)")
    parser.add_argument("--episodes", type=int, default=100, help="victim episodes (default: 100, the paper's)")
    parser.add_argument("--random-episodes", type=int, default=None, help="random-policy episodes (default: = --episodes)")
    parser.add_argument("--seed", type=int, default=0, help="seed of collection, split, training, calibration (default: 0)")
    parser.add_argument("--task", default=None, help="the victim's task, only if the victim does not tell")
    parser.add_argument("--out", default=None, help="artifact folder (default: $OSRL_ARENA_POLICIES or policies/)")
    parser.add_argument("--max-epochs", type=int, default=100, help="training epochs at most (default: 100)")
    parser.add_argument("--patience", type=int, default=10, help="early-stopping patience in epochs (default: 10)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256], help="hidden sizes (default: 256 256)")
    parser.add_argument("--members", type=int, default=5, help="ensemble size (default: 5)")
    parser.add_argument("--horizon", type=int, default=10, help="multistep rollout length (default: 10)")
    parser.add_argument("--calibration-episodes", type=int, default=20, help="clean episodes to calibrate beta (default: 20)")
    parser.add_argument("--detection-episodes", type=int, default=10, help="episodes per eps for TPR/FPR (default: 10)")
    parser.add_argument("--target-fpr", type=float, default=0.01, help="calibrated beta's clean FPR (default: 0.01)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorten episodes (smoke tests only)")
    parser.add_argument("--run", dest="run_dir", default=None,
                        help="run folder of checkpoints; a re-run resumes there (default: runs/dynamics/<victim>-seed<seed>)")


def run(args: argparse.Namespace, command: str | None = None) -> int:
    fields = {k: v for k, v in vars(args).items() if k not in ("run", "command")}
    fields["hidden"] = tuple(fields["hidden"])
    fields["run_dir"] = fields.get("run_dir") or str(default_run_dir(fields["victim"], fields["seed"]))
    command = command or shlex.join(["osrl-arena", *sys.argv[1:]])
    cfg = TrainDynamicsConfig(**fields, command=command)
    for path in train_dynamics(cfg):
        print(path)
    return 0


def run_check(args: argparse.Namespace) -> int:
    return check_dynamics_card(args.name, update=args.update_card)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train-dynamics", help="fit the OSRL shield's dynamics models for a victim",
                                   description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(run=run)
    check = subparsers.add_parser(
        "check-dynamics", help="re-measure a shipped dynamics card's calibration and detection table",
        description="Re-measure a dynamics card's calibrated beta and its detection table (TPR / clean FPR and "
                    "returns per attacker, beta rule and paper eps) with the card's own settings, and compare them "
                    "with the card. Exit 0: they reproduce; 1: something differs. --update-card rewrites the "
                    "detection table (never the calibration, which the calibrated presets read).")
    check.add_argument("name", help="a dynamics artifact in policies/ (e.g. dyn-zhang2020-ddpg-invertedpendulum-mlp) or a path")
    check.add_argument("--update-card", action="store_true",
                       help="write the measured detection table into the card (needs the card's package versions)")
    check.set_defaults(run=run_check)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``scripts/train_dynamics.py``): same options, same errors as the subcommand."""
    import torch

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    parser = argparse.ArgumentParser(prog="train_dynamics.py", description=_DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    command = shlex.join(["python", "scripts/train_dynamics.py", *(sys.argv[1:] if argv is None else argv)])
    try:
        return run(args, command)
    except (ValueError, FileNotFoundError) as err:
        print(f"train-dynamics: error: {err}", file=sys.stderr)
        return 2
