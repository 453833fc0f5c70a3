"""The best-response recipe: a small scan of PPO settings x seeds, every snapshot judged, the strongest shipped.

One PPO run with one setting and one seed is a weak oracle: ATLA (Zhang et al. 2021) scans the adversary's
learning rate, clip range and entropy bonus per victim and keeps the attack with the lowest result over 50
episodes. :func:`train_scan` trains the grid ``learning_rates x ent_coefs x seeds`` of one base
:class:`~osrl_arena.attacks.training.RoleTrainConfig` (each candidate an ordinary resumable run folder,
``RUN/lr{LR}-ent{ENT}-seed{S}/``, candidates in parallel worker processes), saving a snapshot of the policy every
``snapshot_every`` steps. :func:`evaluate_scan` plays every snapshot of every candidate against the run's victim
and shield over ``episodes`` seeded episodes twice: acting on the policy's mean and sampling from its Gaussian
(a policy far from converged scores very differently the two ways: on Walker2d a best response's mean left the
victim above its clean return where its samples took it to a tenth). The selection rule: the snapshot and mode
with the lowest mean victim return (ties: acting on the mean, then the earlier candidate and step).
``RUN/scan.json`` records the grid, every candidate's every result and the selection; :func:`ship_scan` ships
the selected snapshot with that record on its card (``scan``), and ``act: sample`` there when it was selected
sampling, so that it plays as it was judged (each row from its own seeded generator).

The evaluation seeds (``SELECT_SEED + i``) are apart from the training's periodic evaluation (10,000 + i) and
the card's (0 .. n-1), so the card's figures are not the ones the snapshot was selected on.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from osrl_arena.attacks.training import (RoleTrainConfig, config_changes, load_run_model, resolve_config, run_models,
                                         ship_role, train_role, victim_returns)

#: Seeds of the selection episodes: SELECT_SEED + i.
SELECT_SEED = 20_000
SCAN_FORMAT = "osrl_arena attacker scan v1"
#: Workers start from a fresh interpreter (as the tournament's do), never a fork of one holding torch's threads.
_CONTEXT = mp.get_context("forkserver")
RULE = ("the snapshot (any candidate, any step) and mode (acting on the policy's mean, or sampling from it) with "
        "the lowest mean victim return over the selection episodes; ties: acting on the mean, then the earlier "
        "candidate, then the earlier step")
#: A scan record's modes, in the order ties are broken, and what each ships as (the card's ``act``).
MODES = {"deterministic": "mean", "sampled": "sample"}


@dataclass(frozen=True)
class ScanGrid:
    """The settings a scan varies; everything else is the base config's."""

    learning_rates: tuple[float, ...] = (3e-4, 1e-3, 3e-3)
    ent_coefs: tuple[float, ...] = (0.0, 3e-4)
    seeds: tuple[int, ...] = (0, 1)

    def __post_init__(self) -> None:
        for name in ("learning_rates", "ent_coefs", "seeds"):
            values = tuple(getattr(self, name))
            if not values:
                raise ValueError(f"a scan needs at least one value of {name}")
            if len(set(values)) != len(values):
                raise ValueError(f"{name} lists a value twice: {list(values)}")
            object.__setattr__(self, name, values)
        if min(self.learning_rates) <= 0:
            raise ValueError(f"learning rates must be > 0, got {list(self.learning_rates)}")
        if min(self.ent_coefs) < 0:
            raise ValueError(f"entropy coefficients must be >= 0, got {list(self.ent_coefs)}")


def candidate_name(cfg: RoleTrainConfig) -> str:
    return f"lr{cfg.learning_rate:g}-ent{cfg.ent_coef:g}-seed{cfg.seed}"


def candidates(base: RoleTrainConfig, grid: ScanGrid) -> list[tuple[str, RoleTrainConfig]]:
    """``(folder name, config)`` of every candidate of the scan, in grid order (learning rate, entropy, seed)."""
    if base.role != "attacker":
        raise ValueError(f"a scan trains best responses (role attacker), got role {base.role!r}")
    if base.snapshot_every < 1:
        raise ValueError("a scan selects among snapshots: set snapshot_every >= 1 (e.g. a quarter of timesteps)")
    out = []
    for lr in grid.learning_rates:
        for ent in grid.ent_coefs:
            for seed in grid.seeds:
                cfg = dataclasses.replace(base, learning_rate=float(lr), ent_coef=float(ent), seed=int(seed))
                out.append((candidate_name(cfg), cfg))
    return out


def _train_one(config: dict[str, Any], folder: str) -> str:
    # Top-level with plain arguments: it runs in a worker process.
    return str(train_role(RoleTrainConfig(**config), Path(folder)))


def _check_same_scan(run: Path, base: RoleTrainConfig, grid: ScanGrid) -> None:
    path = run / "scan_config.json"
    mine = {"base": asdict(base), "grid": asdict(grid)}
    if path.is_file():
        saved = json.loads(path.read_text())
        diff = [k for k, _, _ in config_changes(saved["base"], base)]
        diff += ["grid"] if saved["grid"] != json.loads(json.dumps(mine["grid"])) else []
        if diff:
            raise ValueError(f"{run} holds a scan with other settings ({', '.join(diff)}); use a new --run folder")
    run.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(mine, indent=1) + "\n")
    os.replace(tmp, path)


def train_scan(base: RoleTrainConfig, grid: ScanGrid, run: str | os.PathLike[str], workers: int = 1) -> list[Path]:
    """Train (or resume) every candidate of the scan in ``run``, ``workers`` at a time; the final models' paths."""
    run = Path(run)
    base = resolve_config(base)  # one clear error here rather than one per worker
    jobs = candidates(base, grid)
    _check_same_scan(run, base, grid)
    if workers <= 1:
        return [Path(_train_one(asdict(cfg), str(run / name))) for name, cfg in jobs]
    with ProcessPoolExecutor(max_workers=workers, mp_context=_CONTEXT) as pool:
        futures = [pool.submit(_train_one, asdict(cfg), str(run / name)) for name, cfg in jobs]
        return [Path(f.result()) for f in futures]


def _stats(returns: np.ndarray) -> dict[str, Any]:
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns))}


def _evaluate_one(config: dict[str, Any], name: str, which: str, steps: int, model_zip: str,
                  norm: dict[str, Any] | None, episodes: int) -> dict[str, Any]:
    """One snapshot's row of the scan record (top-level with plain arguments: it runs in a worker process)."""
    import torch

    from osrl_arena.attacks.training import _agents

    cfg = RoleTrainConfig(**config)
    # A worker's own threads, as the tournament's (two workers with two threads each on two cores spin, ~10x slower).
    torch.set_num_threads(cfg.torch_threads)
    victim, shield, _ = _agents(cfg)
    row: dict[str, Any] = {"candidate": name, "which": which, "timesteps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        for mode, sampled in (("deterministic", False), ("sampled", True)):
            agent = load_run_model(cfg, model_zip, norm, Path(tmp), sampled=sampled)
            row[mode] = _stats(victim_returns(agent, victim, shield, cfg, episodes, seed=SELECT_SEED))
    return row


def evaluate_scan(base: RoleTrainConfig, grid: ScanGrid, run: str | os.PathLike[str], episodes: int = 50,
                  workers: int = 1, log: Any = print) -> dict[str, Any]:
    """Judge every snapshot of every trained candidate (see the module docstring), ``workers`` snapshots at a
    time; write and return ``RUN/scan.json``. The record is the same for any ``workers``: each snapshot's episodes
    are seeded alone."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    run = Path(run)
    base = resolve_config(base)
    jobs = []
    for name, cfg in candidates(base, grid):
        models = run_models(run / name)
        if not models:
            raise FileNotFoundError(f"{run / name} has no snapshot or final model: train the scan first")
        jobs += [(asdict(cfg), name, which, steps, str(model_zip), norm, episodes)
                 for which, steps, model_zip, norm in models]

    def logged(row: dict[str, Any]) -> dict[str, Any]:
        log(f"scan {run.name}: {row['candidate']} {row['which']} ({row['timesteps']} steps): victim return "
            f"{row['deterministic']['mean']:.1f} acting on the mean, {row['sampled']['mean']:.1f} sampling")
        return row

    if workers <= 1:
        results = [logged(_evaluate_one(*job)) for job in jobs]
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=_CONTEXT) as pool:
            futures = [pool.submit(_evaluate_one, *job) for job in jobs]
            results = [logged(f.result()) for f in futures]
    best, mode = min(((i, m) for i in range(len(results)) for m in MODES),
                     key=lambda im: (results[im[0]][im[1]]["mean"], list(MODES).index(im[1]), im[0]))
    record = {"format": SCAN_FORMAT, "grid": {k: list(v) for k, v in asdict(grid).items()},
              "base": {k: v for k, v in asdict(base).items() if k not in ("learning_rate", "ent_coef", "seed")},
              "episodes": episodes, "seeds": [SELECT_SEED, SELECT_SEED + episodes - 1], "rule": RULE,
              "results": results, "selected": {**results[best], "mode": mode}}
    tmp_path = run / ".scan.json.tmp"
    tmp_path.write_text(json.dumps(record, indent=1, allow_nan=False) + "\n")
    os.replace(tmp_path, run / "scan.json")
    return record


def ship_scan(run: str | os.PathLike[str], name: str, **ship_kwargs: Any) -> Path:
    """Ship the snapshot ``RUN/scan.json`` selected, its card carrying the scan's record (``scan``)."""
    from osrl_arena.artifacts import write_atomically

    run = Path(run)
    path = run / "scan.json"
    if not path.is_file():
        raise FileNotFoundError(f"expected {path}: evaluate the scan before shipping it")
    record = json.loads(path.read_text())
    if record.get("format") != SCAN_FORMAT:
        raise ValueError(f"{path} is not a scan record ({SCAN_FORMAT!r}), got format {record.get('format')!r}")
    chosen = record["selected"]
    act = MODES[chosen.get("mode", "deterministic")]  # records from before modes were selected: the mean
    card_path = ship_role(run / chosen["candidate"], name, which=chosen["which"], act=act, **ship_kwargs)
    card = json.loads(card_path.read_text())
    card["scan"] = record
    card["notes"] = (card.get("notes") or "") + (" " if card.get("notes") else "") + (
        f"Selected from a scan of {len(record['results'])} snapshots of "
        f"{len({r['candidate'] for r in record['results']})} candidates ({record['rule']}).")
    zip_path = card_path.with_suffix(".zip")
    write_atomically(((zip_path, zip_path.read_bytes()),
                      (card_path, (json.dumps(card, indent=1, allow_nan=False) + "\n").encode())))
    return card_path


def parse_grid(learning_rates: Sequence[float], ent_coefs: Sequence[float], seeds: Sequence[int]) -> ScanGrid:
    return ScanGrid(tuple(float(v) for v in learning_rates), tuple(float(v) for v in ent_coefs),
                    tuple(int(v) for v in seeds))


__all__ = ["RULE", "SELECT_SEED", "ScanGrid", "candidate_name", "candidates", "evaluate_scan", "parse_grid",
           "ship_scan", "train_scan"]
