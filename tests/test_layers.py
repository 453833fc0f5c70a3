"""The package's layers read top-down: no import points from a lower layer to a higher one.

The order (bottom to top; also in the docstring of ``osrl_arena/__init__.py``)::

    errors <- artifacts <- checkpoints, agents <- env <- osrl_arena (the facade) <- victims, dynamics
        <- shields <- attacks <- tournament <- leaderboard <- cli

A module may import from its own package and from any layer below its own. Two packages on one layer
(``checkpoints`` and ``agents``; ``victims`` and ``dynamics``) import neither each other. ``presets/`` is
data. Every import counts: at the top of a module, inside a function, under ``TYPE_CHECKING``, and a module
named in a string (``importlib.import_module("osrl_arena.x")``, a lazy-import table, an entry point).

No private name (``_x``) is imported from another package, nor read off a module of another package
(``from osrl_arena.victims import sb3; sb3._x``): what a package lends others is public.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "osrl_arena"

#: Bottom to top. A name is a top-level module or subpackage of osrl_arena; "osrl_arena" is its __init__.py.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "presets"),  # presets/: data files, no code
    ("artifacts", "rows"),
    ("checkpoints", "agents"),
    ("env",),
    ("osrl_arena",),  # the facade: re-exports agents + env
    ("victims", "dynamics"),
    ("shields",),
    ("attacks",),
    ("tournament",),
    ("leaderboard",),
    ("cli",),
)
LEVEL = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}
_MODULE_STRING = re.compile(r"osrl_arena(\.\w+)+(:\w+)?")  # "osrl_arena" alone is the distribution


def _module_of(path: str) -> str:
    """``env/play.py`` -> ``osrl_arena.env.play``; ``env/__init__.py`` -> ``osrl_arena.env``."""
    parts = ["osrl_arena", *Path(path).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "osrl_arena"


def _package(module: str, is_init: bool) -> str:
    """The package a module belongs to (``osrl_arena.env`` for env/play.py, ``osrl_arena`` for errors.py)."""
    return module if is_init else module.rpartition(".")[0]


def _imports(tree: ast.AST, module: str, is_init: bool, modules: set[str]):
    """``(line, target module, imported name or None)`` for every import and module string in ``tree``."""
    package = _package(module, is_init)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                if sub in modules:  # ``from osrl_arena import checkpoints``: the submodule
                    yield node.lineno, sub, None
                else:
                    yield node.lineno, source, alias.name
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_STRING.fullmatch(node.value):
            yield node.lineno, node.value.partition(":")[0], None


def _module_aliases(tree: ast.AST, package: str, modules: set[str]) -> dict[str, str]:
    """Local names bound to a module of another package (``from osrl_arena.victims import sb3``)."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                if sub in modules:
                    out[alias.asname or alias.name] = sub
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and alias.name in modules:
                    out[alias.asname] = alias.name
    return {name: mod for name, mod in out.items() if _package(mod, _is_package(mod, modules)) != package}


def _is_package(module: str, modules: set[str]) -> bool:
    return any(m.startswith(module + ".") for m in modules)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def check(sources: dict[str, str]) -> list[str]:
    """The layering problems of a package given as ``{path under osrl_arena/: source}``; [] when none."""
    modules = {_module_of(p) for p in sources}
    problems = []
    for path, text in sorted(sources.items()):
        module, is_init = _module_of(path), Path(path).name == "__init__.py"
        package, unit = _package(module, is_init), _unit(module)
        if unit not in LEVEL:
            problems.append(f"osrl_arena/{path}: package {unit!r} has no layer: add it to LAYERS")
            continue
        tree = ast.parse(text, filename=path)
        for line, target, name in _imports(tree, module, is_init, modules):
            if target != "osrl_arena" and not target.startswith("osrl_arena."):
                continue
            to = _unit(target)
            where = f"osrl_arena/{path}:{line}"
            if to not in LEVEL:
                problems.append(f"{where}: imports {target}, whose package {to!r} has no layer")
            elif to != unit and LEVEL[to] > LEVEL[unit]:
                problems.append(f"{where}: back-arrow from {unit} (layer {LEVEL[unit]}) up to {to} (layer "
                                f"{LEVEL[to]}): imports {target}")
            elif to != unit and LEVEL[to] == LEVEL[unit]:
                problems.append(f"{where}: sideways arrow between {unit} and {to} (both layer {LEVEL[unit]}): "
                                f"imports {target}")
            target_package = _package(target, _is_package(target, modules) or target == "osrl_arena")
            if name and _private(name) and target_package != package:
                problems.append(f"{where}: private name {name} of {target} imported into {package}")
        aliases = _module_aliases(tree, package, modules)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and _private(node.attr)):
                problems.append(f"osrl_arena/{path}:{node.lineno}: private name {node.attr} of "
                                f"{aliases[node.value.id]} read from {package}")
    return problems


def _package_sources() -> dict[str, str]:
    return {p.relative_to(PACKAGE).as_posix(): p.read_text(encoding="utf-8") for p in sorted(PACKAGE.rglob("*.py"))}


def test_no_back_arrows_and_no_private_names_across_packages():
    sources = _package_sources()
    assert len(sources) > 40  # the walk found the package
    problems = check(sources)
    assert not problems, "the layers do not read top-down:\n" + "\n".join(problems)


def test_every_package_has_a_layer():
    units = {_unit(_module_of(p)) for p in _package_sources()} | {p.name for p in PACKAGE.iterdir() if p.is_dir()
                                                                  and not p.name.startswith(("_", "."))}
    assert units - {"osrl_arena"} <= set(LEVEL), sorted(units - set(LEVEL))


def test_the_package_docstring_names_the_same_order():
    import osrl_arena

    lines = (osrl_arena.__doc__ or "").splitlines()
    start = next((i for i, line in enumerate(lines) if "errors <- artifacts" in line), len(lines))
    order = lines[start:start + 1]
    for line in lines[start + 1:]:
        if not line.strip().startswith("<-"):
            break
        order.append(line)
    named = re.findall(r"\w+", " ".join(order).replace("(the facade)", ""))
    assert named == [unit for layer in LAYERS for unit in layer if unit != "presets"], order


SYNTHETIC = {
    "__init__.py": "from osrl_arena.env import play\n",
    "errors.py": "class ArenaError(Exception):\n    pass\n",
    "env/__init__.py": "",
    "env/play.py": "from osrl_arena.errors import ArenaError\n_pads = 1\n",
    "victims/__init__.py": "",
    "victims/sb3.py": "_helper = 1\n",
    "dynamics/__init__.py": "",
    "shields/__init__.py": "",
    "attacks/__init__.py": "",
    "tournament/__init__.py": "",
    "cli/__init__.py": "from osrl_arena.tournament import run\n",
}


def test_a_clean_synthetic_package_passes():
    assert check(SYNTHETIC) == []


@pytest.mark.parametrize(
    "path, source, expected",
    [
        ("env/cli.py", "def f():\n    from osrl_arena.attacks.registry import NAMES\n",
         "osrl_arena/env/cli.py:2: back-arrow from env (layer 3) up to attacks (layer 7)"),
        ("attacks/training.py", "import osrl_arena.tournament.engine\n", "back-arrow from attacks (layer 7) up to tournament"),
        ("errors.py", "from osrl_arena import env\n", "back-arrow from errors (layer 0) up to env"),
        ("errors.py", "from osrl_arena import ArenaEnv\n", "back-arrow from errors (layer 0) up to osrl_arena"),
        ("env/lazy.py", "import importlib\nimportlib.import_module('osrl_arena.cli')\n", "up to cli"),
        ("env/lazy.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from osrl_arena.victims import sb3\n",
         "osrl_arena/env/lazy.py:3: back-arrow from env (layer 3) up to victims"),
        ("dynamics/pipeline.py", "from osrl_arena.victims import load_victim\n", "sideways arrow between dynamics and victims"),
        ("tournament/engine.py", "from osrl_arena.env.play import _pads\n",
         "private name _pads of osrl_arena.env.play imported into osrl_arena.tournament"),
        ("attacks/training.py", "from osrl_arena.victims import sb3\nsb3._helper\n",
         "osrl_arena/attacks/training.py:2: private name _helper of osrl_arena.victims.sb3 read from osrl_arena.attacks"),
        ("env/batch.py", "from .play import _pads\n", None),  # same package: fine
        ("tournament/runner.py", "from ..env.play import play_episode\n", None),  # relative, downwards: fine
        ("env/bad.py", "from ..attacks import x\n", "back-arrow from env (layer 3) up to attacks"),
        ("newpkg/__init__.py", "", "package 'newpkg' has no layer"),
    ],
)
def test_a_planted_problem_is_found(path: str, source: str, expected: str | None):
    problems = check({**SYNTHETIC, path: source})
    if expected is None:
        assert problems == []
    else:
        assert len(problems) == 1 and expected in problems[0], problems
