"""Running a tournament: cells to workers (local processes or Ray), rows to the store, resumable.

A cell is the unit of the store: the parent writes each cell's rows in one transaction. The unit of work is a
*group*: the cells that differ only in their attack rate (same task, victim, attacker, shield, eps, schedule),
whose missing episodes one worker plays as one lockstep batch with :func:`osrl_arena.env.batch.play_batch`
(the agents' per-step Python paid once for all of them), each cell's episodes in batch blocks of their own
rows, so every row is what the cell played alone would give (:func:`osrl_arena.rows.layout`). An attacker
that reads ``spec.attack_rate`` (a timed attack without its own target rate) plays its group cell by cell.
The rows depend only on the config and seeds, never on the backend, the worker or the grouping.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import threading
import time
import uuid
from functools import lru_cache
from typing import Any, Callable

from osrl_arena.artifacts import file_sha256
from osrl_arena.env.arena import ArenaEnv
from osrl_arena.errors import ArenaError
from osrl_arena.tournament.config import Cell, Tournament
from osrl_arena.env.batch import play_batch
from osrl_arena.tournament.store import Store, process_alive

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


@lru_cache(maxsize=64)
def cell_identity(victim: str, attacker: str, shield: str) -> dict[str, str]:
    """What a cell's rows record of its artifacts: the victim's sha256, the shield's id and the sha256 of its
    files (:func:`~osrl_arena.shields.presets.shield_sha256`), and the attacker's id (a learned attacker's with
    its file's sha256)."""
    from osrl_arena.shields.presets import make_shield, shield_id, shield_sha256

    attacker_id = attacker
    if attacker.startswith("learned:"):
        attacker_id = f"{attacker}@{file_sha256(attacker[len('learned:'):])[:16]}"
    return {
        "victim_sha256": str(getattr(_victim(victim), "sha256", "")),
        "shield_id": shield_id(shield),
        "shield_sha256": shield_sha256(make_shield(shield, victim)),
        "attacker_id": attacker_id,
    }


def build_agents(cell: Cell, spec: Any) -> tuple[Any, Any, Any, dict[str, str]]:
    """The attacker, shield and victim of ``cell``, set up for the arena ``spec``, and their identities."""
    from osrl_arena.attacks.registry import make_opponents

    victim = _victim(cell.victim)
    victim.setup(spec)
    attacker, shield = make_opponents(cell.attacker, cell.shield, victim, cell.victim, spec)
    return attacker, shield, victim, cell_identity(cell.victim, cell.attacker, cell.shield)


#: Episodes of a group played in one lockstep batch: memory stays bounded however many it has.
MAX_BATCH = 256

#: This process's Gymnasium envs per task, kept from cell to cell (each episode resets its env).
_TASK_ENVS: dict[str, list[Any]] = {}


def _task_envs(task: str, n: int) -> list[Any]:
    """``n`` Gymnasium envs of ``task`` for one cell's arenas, made once per process and kept for later cells."""
    import gymnasium as gym

    pool = _TASK_ENVS.setdefault(task, [])
    while len(pool) < n:
        pool.append(gym.make(task))
    return pool[:n]


def _arena_kwargs(cell: Cell) -> dict[str, Any]:
    kwargs: dict[str, Any] = dict(
        task=cell.task, eps=cell.eps, attack_rate=cell.attack_rate, schedule=cell.schedule, burst_length=cell.burst_length,
        eps_unit=cell.eps_unit,
    )
    if cell.eps_unit == "scale":
        kwargs["obs_scale"] = _victim(cell.victim).card["obs_scale"]
    if cell.max_episode_steps:
        kwargs["max_episode_steps"] = cell.max_episode_steps
    return kwargs


def group_key(cell: Cell) -> tuple:
    """What the cells of one group share: everything but the attack rate."""
    return (cell.task, cell.victim, cell.attacker, cell.shield, cell.eps, cell.schedule, cell.max_episode_steps,
            cell.burst_length, cell.eps_unit)


def play_cells(
    tournament: str, parts: list[tuple[Cell, list[int], list[int]]]
) -> list[tuple[list[dict[str, Any]], float]]:
    """Play the given episodes (indices, seeds) of each cell of a group (cells equal up to the attack rate,
    :func:`group_key`) as one lockstep batch; return each cell's rows and wall time (the group's wall time
    split between its cells by their task steps)."""
    import torch

    torch.set_num_threads(int(os.environ.get("OSRL_ARENA_TORCH_THREADS", "1")))
    start = time.perf_counter()
    first = parts[0][0]
    if any(group_key(c) != group_key(first) for c, _, _ in parts):
        raise ValueError(f"play_cells plays cells that differ only in attack rate, got {[c.key for c, _, _ in parts]}")
    specs: dict[float, Any] = {}
    owner, seeds_all, arenas = [], [], []
    tasks = _task_envs(first.task, min(sum(len(s) for _, _, s in parts), MAX_BATCH))
    for k, (cell, _, seeds) in enumerate(parts):
        for seed in seeds:
            env = ArenaEnv(**_arena_kwargs(cell), task_env=tasks[len(arenas) % MAX_BATCH])
            env.spec = specs.setdefault(cell.attack_rate, env.spec)  # one spec object per rate
            owner.append(k), seeds_all.append(seed), arenas.append(env)
    attacker, shield, victim, ids = build_agents(first, arenas[0].spec)
    if len(specs) > 1 and getattr(attacker, "reads_attack_rate", False):
        return [play_cells(tournament, [part])[0] for part in parts]
    records = []
    for lo in range(0, len(seeds_all), MAX_BATCH):
        records += play_batch(attacker, shield, victim, seeds_all[lo : lo + MAX_BATCH], arenas=arenas[lo : lo + MAX_BATCH])
    wall = time.perf_counter() - start
    out = []
    steps = max(1, sum(r.length for r in records))
    for k, (cell, episodes, _) in enumerate(parts):
        mine = [r for r, o in zip(records, owner) if o == k]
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
            for ep, rec in zip(episodes, mine)
        ]
        out.append((rows, wall * sum(r.length for r in mine) / steps))
    return out


def play_cell(tournament: str, cell: Cell, episodes: list[int], seeds: list[int]) -> tuple[list[dict[str, Any]], float]:
    """Play the given episodes (indices, seeds) of ``cell``; return their rows and the wall time."""
    return play_cells(tournament, [(cell, episodes, seeds)])[0]


Job = tuple[str, Cell, list[int], list[int]]


def _play_job(group: list[Job]) -> list[tuple[str, list[dict[str, Any]], float]]:
    """Play a group of jobs (one tournament, cells equal up to the attack rate): ``(cell key, rows, wall)`` each."""
    results = play_cells(group[0][0], [(cell, episodes, seeds) for _, cell, episodes, seeds in group])
    return [(job[1].key, rows, wall) for job, (rows, wall) in zip(group, results)]


def group_jobs(jobs: list[Job]) -> list[list[Job]]:
    """The jobs in groups of :func:`group_key` (in the order of each group's first job)."""
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        groups.setdefault((job[0], *group_key(job[1])), []).append(job)
    return list(groups.values())


def _worker_init(parent: int) -> None:
    # Ctrl-C goes to the parent, which stops the pool; workers should not print tracebacks of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    sys.stderr = _Orphanable(sys.stderr, parent)  # a result sent to a dead parent breaks the pipe: say nothing

    def watch() -> None:  # a worker outlives a SIGKILLed parent by at most a second
        while True:
            time.sleep(1.0)
            if not process_alive(parent):
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="osrl-arena-parent-watch").start()


class _Orphanable:
    """A worker's stderr that goes quiet once the parent is gone (nobody is left to read it)."""

    def __init__(self, stream: Any, parent: int) -> None:
        self._stream, self._parent = stream, parent

    def write(self, text: str) -> int:
        return self._stream.write(text) if process_alive(self._parent) else len(text)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def _coords(cell: Cell) -> tuple:
    return (cell.task, cell.victim, cell.attacker, cell.shield, cell.eps, cell.attack_rate, cell.schedule,
            cell.max_episode_steps, cell.burst_length, cell.eps_unit)


def _missing(t: Tournament, cell: Cell, have: dict[int, tuple[int, str, str, str]]) -> Job | None:
    """The job playing ``cell``'s missing episodes, or None; refuse stored episodes of another question."""
    seeds = t.episode_seeds()
    stale = [i for i, stored in have.items() if i < len(seeds) and stored[0] != seeds[i]]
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
    return (t.name, cell, missing, [seeds[i] for i in missing]) if missing else None


def pending_jobs(t: Tournament, store: Store) -> list[Job]:
    """The (tournament, cell, episode indices, seeds) still to play, in the config's order.

    Raises:
        ArenaError: the store holds episodes of this tournament's cells with other seeds (the config's ``seed``
            changed) or made by other artifacts (a victim, dynamics model or learned attacker was replaced):
            their rows answer another question, and playing over them would mix the two.
    """
    done = store.done_episodes(t.name)
    jobs = [_missing(t, cell, done.get(_coords(cell), {})) for cell in t.cells]
    return [job for job in jobs if job is not None]


def _check_artifacts(name: str, cell: Cell, stored: set[tuple[str, str, str]]) -> None:
    """Refuse to resume a cell whose stored rows were made by other artifacts (sha256 of each)."""
    ids = cell_identity(cell.victim, cell.attacker, cell.shield)
    now = (ids["victim_sha256"], ids["shield_sha256"], ids["attacker_id"])
    what = (f"victim {cell.victim} with sha256", f"shield {cell.shield} with dynamics sha256", "attacker")
    for j, label in enumerate(what):
        bad = sorted({s[j] for s in stored if s[j] and s[j] != now[j]})
        if bad:
            old, new = (bad[0][:12] + "...", now[j][:12] + "...") if j < 2 else (bad[0], now[j])
            raise ArenaError(
                f"the store's episodes of cell {cell.key} of tournament {name!r} were played by {label} {old}, but "
                f"the config's is {new}; give the tournament a new name or a new --db"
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
    """Play every missing episode of ``t`` into the store ``db``; return a summary.

    Each cell is claimed in the store just before it is handed to a worker, so runs of the same tournament on
    one store share the cells: a cell another live run holds is left to it, and this run waits for it to be
    written (or takes it over if that run dies) before returning.
    """
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    store = Store(db)
    try:
        jobs = pending_jobs(t, store)
        if jobs and not store.writable:
            raise ArenaError(
                f"results store {db} is read-only and {len(jobs)} of the {len(t.cells)} cells of tournament "
                f"{t.name!r} are missing from it; make it writable, or copy it and pass the copy as --db"
            )
    except BaseException:
        store.close()
        raise
    total_cells = len(t.cells)
    summary = {"cells": total_cells, "cells_played": 0, "cells_skipped": total_cells - len(jobs), "episodes": 0,
               "cells_by_others": 0}
    if not jobs:
        store.close()
        return summary
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    run = uuid.uuid4().hex
    bar = _progress_bar(len(jobs), t.name, progress)
    beat = _Heartbeat(db, run)
    executor = _executor(backend, workers, address)
    try:
        queue, waiting, in_flight = group_jobs(jobs), [], 0
        while queue or waiting or in_flight:
            while queue and in_flight < executor.capacity:
                group = []
                for job in queue.pop(0):
                    if not store.claim(t.name, job[1].key, run):
                        waiting.append(job)  # another live run plays it
                        continue
                    fresh = _missing(t, job[1], store.done_episodes(t.name).get(_coords(job[1]), {}))
                    if fresh is None:  # written by another run since this one started
                        store.release_cell(t.name, job[1].key, run)
                        summary["cells_by_others"] += 1
                        bar.update(1)
                        continue
                    group.append(fresh)
                if group:
                    executor.submit(group)
                    in_flight += 1
            if not queue and not in_flight and waiting:
                queue, waiting = _still_waiting(t, store, waiting, summary, bar)
                queue = group_jobs(queue)
                continue
            for results in executor.poll(timeout=1.0):
                in_flight -= 1
                for key, rows, wall in results:
                    store.write_cell(rows, t.name, key, wall, backend, run=run)
                    summary["cells_played"] += 1
                    summary["episodes"] += len(rows)
                    bar.update(1)
                    if on_cell is not None:
                        on_cell(key, len(rows))
        executor.close()
    except BaseException:
        executor.terminate()
        raise
    finally:
        beat.stop()
        bar.close()
        store.release(run)
        store.close()
    summary["wall_s"] = time.perf_counter() - start
    return summary


def _still_waiting(t: Tournament, store: Store, waiting: list[Job], summary: dict[str, Any], bar: Any) -> tuple[list, list]:
    """Cells held by other runs: those now written are done; those whose run died go back into the queue."""
    time.sleep(1.0)
    done = store.done_episodes(t.name)
    queue, still = [], []
    for job in waiting:
        cell = job[1]
        if _missing(t, cell, done.get(_coords(cell), {})) is None:
            summary["cells_by_others"] += 1
            bar.update(1)
        elif store.claimed(t.name, cell.key):
            still.append(job)
        else:
            queue.append(job)
    return queue, still


class _Heartbeat:
    """Refreshes a run's claims every few seconds from a thread with its own connection."""

    def __init__(self, db: str, run: str, every_s: float = 10.0) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, args=(db, run, every_s), daemon=True,
                                        name="osrl-arena-heartbeat")
        self._thread.start()

    def _beat(self, db: str, run: str, every_s: float) -> None:
        store = Store(db)
        try:
            while not self._stop.wait(every_s):
                store.heartbeat(run)
        finally:
            store.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _progress_bar(n: int, name: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=n, desc=f"tournament {name}", unit="cell", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


Result = list[tuple[str, list, float]]  # one group's (cell key, rows, wall) per cell


class _Inline:
    """Plays each job in this process, at the next :meth:`poll`."""

    capacity = 1

    def __init__(self) -> None:
        self._jobs: list[list[Job]] = []

    def submit(self, job: list[Job]) -> None:
        self._jobs.append(job)

    def poll(self, timeout: float) -> list[Result]:
        return [_play_job(self._jobs.pop(0))] if self._jobs else []

    def close(self) -> None:
        pass

    terminate = close


class _Pool:
    """A pool of local worker processes (forkserver), one job in flight per worker."""

    def __init__(self, workers: int) -> None:
        ctx = mp.get_context("forkserver" if sys.platform != "win32" else "spawn")
        self.capacity = workers
        self._done: queue_mod.Queue = queue_mod.Queue()
        self._pool = ctx.Pool(workers, initializer=_worker_init, initargs=(os.getpid(),))

    def submit(self, job: list[Job]) -> None:
        self._pool.apply_async(_play_job, (job,), callback=self._done.put, error_callback=self._done.put)

    def poll(self, timeout: float) -> list[Result]:
        out = []
        try:
            out.append(self._done.get(timeout=timeout))
            while True:
                out.append(self._done.get_nowait())
        except queue_mod.Empty:
            pass
        for r in out:
            if isinstance(r, BaseException):
                raise r
        return out

    def close(self) -> None:
        self._pool.close()
        self._pool.join()

    def terminate(self) -> None:
        self._pool.terminate()
        self._pool.join()


class _Ray:
    """Ray tasks, on a local instance started here or an existing cluster at ``address``."""

    def __init__(self, workers: int, address: str | None) -> None:
        try:
            import ray
        except ImportError as err:
            raise ValueError("--backend ray needs Ray: pip install 'osrl_arena[ray]'") from err
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = workers
            ray.init(**kwargs)
            self._started = True
        self.capacity = int(ray.available_resources().get("CPU", workers)) if address else workers
        self._remote = ray.remote(num_cpus=1)(_play_job)
        self._pending: list = []

    def submit(self, job: list[Job]) -> None:
        self._pending.append(self._remote.remote(job))

    def poll(self, timeout: float) -> list[Result]:
        if not self._pending:
            return []
        ready, self._pending = self._ray.wait(self._pending, num_returns=1, timeout=timeout)
        return [self._ray.get(ref) for ref in ready]

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False

    def terminate(self) -> None:
        for ref in self._pending:
            self._ray.cancel(ref, force=True)
        self.close()


def _executor(backend: str, workers: int, address: str | None) -> Any:
    if backend == "ray":
        return _Ray(workers, address)
    return _Pool(workers) if workers > 1 else _Inline()
