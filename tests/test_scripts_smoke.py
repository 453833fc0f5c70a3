"""Every user tool in scripts/, every benchmark in benchmarks/ and every driver in experiments/ runs.

Each file answers ``--help`` with exit code 0 (in a subprocess, as a user runs it); the benchmarks and the
cheap tools also make a tiny real run. The tools with their own tests (tests/test_docs_scripts.py,
test_reproduce_paper.py, test_stop_at_checkpoint.py, test_watch_checkpoints.py, test_victims.py,
test_dynamics.py) are run for real there.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FILES = sorted(str(p.relative_to(REPO)) for d in ("scripts", "benchmarks", "experiments") for p in (REPO / d).glob("*.py"))
ENV = {**os.environ, "OSRL_ARENA_TORCH_THREADS": "1", "MPLBACKEND": "Agg"}


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)


# ``FILE --help`` for each of a list of files, run as ``python FILE --help`` runs it (``__main__``, the file's
# folder first on sys.path), but in one process so torch is imported once: JSON {file: [exit code, out, err]}.
_HELPS = r"""
import contextlib, io, json, runpy, sys
out = {}
for path in sys.argv[1:]:
    stdout, stderr, code = io.StringIO(), io.StringIO(), 0
    sys.argv, saved_path = [path, "--help"], list(sys.path)
    sys.path.insert(0, path.rsplit("/", 1)[0])
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            runpy.run_path(path, run_name="__main__")
        except SystemExit as exit:
            code = exit.code if isinstance(exit.code, int) else (0 if exit.code is None else 1)
        except BaseException as err:
            code, _ = 1, print(repr(err), file=sys.stderr)
    sys.path[:] = saved_path
    out[path] = [code, stdout.getvalue(), stderr.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps() -> dict[str, subprocess.CompletedProcess]:
    """``FILE --help`` for every file: two processes, each running half of the files (see _HELPS)."""
    import json

    halves = [FILES[0::2], FILES[1::2]]
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = list(pool.map(lambda files: _run("-c", _HELPS, *files, timeout=300), halves))
    out = {}
    for proc in done:
        assert proc.returncode == 0, proc.stderr[-2000:]
        for path, (code, stdout, stderr) in json.loads(proc.stdout.strip().splitlines()[-1]).items():
            out[path] = subprocess.CompletedProcess([path, "--help"], code, stdout, stderr)
    return out


def test_the_folders_hold_what_they_should():
    assert {"scripts/import_sa_ddpg.py", "scripts/reproduce_paper.py", "benchmarks/bench.py"} <= set(FILES)
    assert not list((REPO / "scripts").glob("*.sh")), "shell queues belong in experiments/README.md"
    assert not list((REPO / "scripts").glob("bench*.py")), "benchmarks live in benchmarks/"


@pytest.mark.parametrize("path", FILES)
def test_help_exits_0(helps, path: str):
    done = helps[path]
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


@pytest.mark.slow  # 11 s; its --help runs in the default suite
def test_bench_tiny_run():
    done = _run("benchmarks/bench.py", "--envs", "2", "--steps", "40", "--episode-steps", "10", "--repeats", "1")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "batched engine (2 envs)" in done.stdout and "targets:" in done.stdout


@pytest.mark.slow  # a 25-cell block of one-episode cells; its --help runs in the default suite
def test_bench_grid_tiny_run():
    done = _run("benchmarks/bench_grid.py", "--tasks", "InvertedPendulum-v5", "--episodes", "1")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "InvertedPendulum-v5" in done.stdout and "x" in done.stdout.splitlines()[-1]


def test_compare_rows_finds_equal_and_changed_episodes(tmp_path):
    import pandas as pd

    same = _run("scripts/compare_rows.py", "docs/data/quick.csv.gz", "docs/data/quick.csv.gz")
    assert same.returncode == 0 and " 0 differ" in same.stdout, same.stdout + same.stderr
    rows = pd.read_csv(REPO / "docs" / "data" / "quick.csv.gz")
    rows.loc[3, "return"] += 1e-9  # one episode's return, one rounding step or so away
    changed = tmp_path / "changed.csv"
    rows.to_csv(changed, index=False)
    diff = _run("scripts/compare_rows.py", str(changed), "docs/data/quick.csv.gz")
    assert diff.returncode == 1 and " 1 differ" in diff.stdout, diff.stdout + diff.stderr


def test_bench_arena_tiny_run():
    done = _run("benchmarks/bench_arena.py", "--chunk", "100", "--pairs", "3")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "x raw" in done.stdout


@pytest.mark.slow  # 12 s; its --help runs in the default suite
def test_bench_victim_training_tiny_run():
    done = _run("benchmarks/bench_victim_training.py", "--steps", "3", "--warmup", "50")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "SA-DDPG" in done.stdout


@pytest.mark.slow  # 11 s; its --help runs in the default suite
def test_bench_attacker_training_tiny_run():
    args = ["--tasks", "InvertedPendulum-v5", "--steps", "64", "--repeats", "1", "--n-envs", "1", "--vec-env", "dummy",
            "--methods", "rl", "shield", "--attacker", "mix(uniform:1,none:1)", "--rows", "4"]
    done = _run("benchmarks/bench_attacker_training.py", *args)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "InvertedPendulum-v5" in done.stdout and "attacker mix(uniform:1,none:1)" in done.stdout
    assert "rows=4" in done.stdout and "batched/role" in done.stdout


def test_attack_table_on_committed_rows(tmp_path: Path):
    done = _run("scripts/attack_table.py", "docs/data/quick.csv.gz")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "fgsm-critic" in done.stdout and "tpr" in done.stdout
    missing = _run("scripts/attack_table.py", str(tmp_path / "none.db"))
    assert missing.returncode == 2 and missing.stderr.startswith("attack_table:") and len(missing.stderr.splitlines()) == 1
