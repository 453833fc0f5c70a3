"""Running a tournament: cells to workers (local processes or Ray), rows to the store, resumable.

A cell is the unit of work: one worker plays all of its missing episodes in lockstep with
:func:`osrl_arena.tournament.engine.play_batch` and returns their rows; the parent writes them in one
transaction. The rows depend only on the config and seeds, never on the backend or the worker.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from functools import lru_cache
from typing import Any, Callable, Iterable

from osrl_arena.env.arena import ArenaEnv
from osrl_arena.errors import ArenaError
from osrl_arena.tournament.config import Cell, Tournament
from osrl_arena.tournament.engine import play_batch
from osrl_arena.tournament.store import Store

BACKENDS = ("local", "ray")


@lru_cache(maxsize=1)
def package_versions() -> str:
    """The versions a result row records, as sorted JSON (one string per run)."""
    from osrl_arena.artifacts import package_versions as versions

    return json.dumps(versions(), sort_keys=True)


@lru_cache(maxsize=32)
def _victim(name: str) -> Any:
    from osrl_arena.victims import load_victim

    return load_victim(name)


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def build_agents(cell: Cell, spec: Any) -> tuple[Any, Any, Any, dict[str, str]]:
    """The attacker, shield and victim of ``cell``, set up for the arena ``spec``, and their identities."""
    from osrl_arena.attacks.registry import make_opponents
    from osrl_arena.shields.presets import get_preset

    victim = _victim(cell.victim)
    victim.setup(spec)
    attacker, shield = make_opponents(cell.attacker, cell.shield, victim, cell.victim, spec)
    dyn = getattr(shield, "dynamics", None)
    shield_sha = getattr(dyn, "sha256", "") or getattr(shield, "sha256", "") or ""
    ids = {
        "victim_sha256": getattr(victim, "sha256", ""),
        "shield_id": get_preset(cell.shield).id,
        "shield_sha256": str(shield_sha),
        "attacker_id": cell.attacker if not cell.attacker.startswith("learned:") else
        f"{cell.attacker}@{_file_sha256(cell.attacker[len('learned:'):])[:16]}",
    }
    return attacker, shield, victim, ids


def play_cell(tournament: str, cell: Cell, episodes: list[int], seeds: list[int]) -> tuple[list[dict[str, Any]], float]:
    """Play the given episodes (indices, seeds) of ``cell``; return their rows and the wall time."""
    import torch

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    start = time.perf_counter()
    kwargs: dict[str, Any] = dict(
        task=cell.task, eps=cell.eps, attack_rate=cell.attack_rate, schedule=cell.schedule, burst_length=cell.burst_length,
        eps_unit=cell.eps_unit,
    )
    if cell.eps_unit == "scale":
        kwargs["obs_scale"] = _victim(cell.victim).card["obs_scale"]
    if cell.max_episode_steps:
        kwargs["max_episode_steps"] = cell.max_episode_steps
    arenas = [ArenaEnv(**kwargs) for _ in seeds]
    spec = arenas[0].spec
    for env in arenas[1:]:
        env.spec = spec  # one spec object, so agents are set up once
    attacker, shield, victim, ids = build_agents(cell, spec)
    records = play_batch(attacker, shield, victim, seeds, arenas=arenas)
    for env in arenas:
        env.close()
    base = {"tournament": tournament, **cell.as_dict(), **ids, "versions": package_versions()}
    rows = [
        {
            **base,
            "episode": ep,
            "seed": rec.seed,
            "return": rec.return_,
            "length": rec.length,
            "attacked_steps": rec.attacked_steps,
            "detections": rec.detections,
            "detected_attacked": rec.detected_attacked,
            "terminated": int(rec.terminated),
        }
        for ep, rec in zip(episodes, records)
    ]
    return rows, time.perf_counter() - start


def _play_job(job: tuple[str, Cell, list[int], list[int]]) -> tuple[str, list[dict[str, Any]], float]:
    tournament, cell, episodes, seeds = job
    rows, wall = play_cell(tournament, cell, episodes, seeds)
    return cell.key, rows, wall


def _worker_init() -> None:
    # Ctrl-C goes to the parent, which stops the pool; workers should not print tracebacks of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def pending_jobs(t: Tournament, store: Store) -> list[tuple[str, Cell, list[int], list[int]]]:
    """The (tournament, cell, episode indices, seeds) still to play, longest-running cells first.

    Raises:
        ArenaError: the store holds episodes of this tournament's cells with other seeds (the config's ``seed``
            changed) or made by other artifacts (a victim or dynamics model was replaced): their rows answer
            another question, and playing over them would mix the two.
    """
    done = store.done_episodes(t.name)
    seeds = t.episode_seeds()
    jobs = []
    for cell in t.cells:
        coords = (cell.task, cell.victim, cell.attacker, cell.shield, cell.eps, cell.attack_rate, cell.schedule,
                  cell.max_episode_steps, cell.burst_length, cell.eps_unit)
        have = done.get(coords, {})
        stale = [i for i, (seed, _, _) in have.items() if i < len(seeds) and seed != seeds[i]]
        if stale:
            i = stale[0]
            raise ArenaError(
                f"the store already holds {len(stale)} episodes of cell {cell.key} of tournament {t.name!r} played with "
                f"other seeds (episode {i}: seed {have[i][0]}, the config's is {seeds[i]}); give the tournament a new "
                "name or a new --db"
            )
        if have:
            _check_artifacts(t.name, cell, {v[1:] for v in have.values()})
        missing = [i for i in range(t.episodes) if i not in have]
        if missing:
            jobs.append((t.name, cell, missing, [seeds[i] for i in missing]))
    return jobs


def _check_artifacts(name: str, cell: Cell, stored: set[tuple[str, str]]) -> None:
    """Refuse to resume a cell whose stored rows were made by another victim or dynamics model (sha256)."""
    victim_sha = str(getattr(_victim(cell.victim), "sha256", ""))
    bad = {v for v, _ in stored if v and v != victim_sha}
    if bad:
        raise ArenaError(
            f"the store's episodes of cell {cell.key} of tournament {name!r} were played by victim {cell.victim} with "
            f"sha256 {sorted(bad)[0][:12]}..., but policies/ now holds {victim_sha[:12]}...; give the tournament a new "
            "name or a new --db"
        )


def run_tournament(
    t: Tournament,
    db: str,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    on_cell: Callable[[str, int], None] | None = None,
) -> dict[str, Any]:
    """Play every missing episode of ``t`` into the store ``db``; return a summary."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    store = Store(db)
    try:
        jobs = pending_jobs(t, store)
    except BaseException:
        store.close()
        raise
    total_cells = len(t.cells)
    summary = {"cells": total_cells, "cells_played": 0, "cells_skipped": total_cells - len(jobs), "episodes": 0}
    if not jobs:
        store.close()
        return summary
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    bar = _progress_bar(len(jobs), t.name, progress)
    try:
        for key, rows, wall in _results(jobs, backend, workers, address):
            store.write_cell(rows, t.name, key, wall, backend)
            summary["cells_played"] += 1
            summary["episodes"] += len(rows)
            bar.update(1)
            if on_cell is not None:
                on_cell(key, len(rows))
    finally:
        bar.close()
        store.close()
    summary["wall_s"] = time.perf_counter() - start
    return summary


def _progress_bar(n: int, name: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=n, desc=f"tournament {name}", unit="cell", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


def _results(jobs: list, backend: str, workers: int, address: str | None) -> Iterable[tuple[str, list, float]]:
    if backend == "ray":
        yield from _ray_results(jobs, workers, address)
        return
    if workers <= 1:
        for job in jobs:
            yield _play_job(job)
        return
    ctx = mp.get_context("forkserver" if sys.platform != "win32" else "spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, maxtasksperchild=None)
    try:
        yield from pool.imap_unordered(_play_job, jobs)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _ray_results(jobs: list, workers: int, address: str | None) -> Iterable[tuple[str, list, float]]:
    try:
        import ray
    except ImportError as err:
        raise ValueError("--backend ray needs Ray: pip install 'osrl_arena[ray]'") from err
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = workers
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_play_job)
        pending = [remote.remote(job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()
