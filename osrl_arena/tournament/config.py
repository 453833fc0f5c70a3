"""Tournament configs: a TOML file naming tasks, victims, attackers, shields, eps, attack rates and schedules.

.. code-block:: toml

    name = "quick"
    episodes = 5          # per cell
    seed = 0              # episode i of every cell has seed 100_000 * seed + i (common random numbers)

    [[block]]
    task = "InvertedPendulum-v5"
    victims = ["ddpg-invertedpendulum"]
    attackers = ["none", "uniform", "fgsm-critic", "pgd-action", "shield-aware"]
    shields = ["passthrough", "osrl-paper"]
    eps = [1.5]           # or "paper": the task's three paper eps levels
    # eps_unit = "scale"  # eps in units of each victim's fixed per-feature scale (its card's obs_scale:
    #                     # SA_DDPG's state_std, the paper's units); default "raw"
    attack_rates = [0.25, 1.0]
    schedules = ["bernoulli"]
    # defenders = [["ddpg-x", "passthrough"], ["sa-ddpg-x", "passthrough"], ["ddpg-x", "osrl-paper"]]
    #   instead of victims x shields, when only some pairs are wanted (the paper's Table 1)
    # max_episode_steps = 1000

The grid of a block is the product of its lists. A cell with attack rate 0 (or attacker ``none``) is
a clean cell: it is played once per (task, victim, shield, eps), as attacker ``none`` with rate 0.
Everything is validated before any episode runs; each error names its field.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from osrl_arena.env.tasks import get_task
from osrl_arena.env.threat import SCHEDULES
from osrl_arena.errors import ArenaError, ConfigError

PRESETS = ("quick", "quick-self-trained", "paper")
#: Episode i of every cell has seed SEED_STRIDE * seed + i; seeds are stored as SQLite's 63-bit integers.
SEED_STRIDE = 100_000
MAX_SEED = 2**63 - 1
#: Grids of more episodes than this get a warning with the count before they start.
LARGE_GRID = 100_000
_TOP = {"name": str, "episodes": int, "seed": int, "block": list, "description": str}
_BLOCK = {
    "task": str,
    "victims": list,
    "attackers": list,
    "shields": list,
    "eps": (list, str),
    "attack_rates": list,
    "schedules": list,
    "defenders": list,
    "max_episode_steps": int,
    "burst_length": (int, float),
    "eps_unit": str,
}
#: Units of eps a tournament block may use (``std`` needs an estimate per victim: use the arena directly).
EPS_UNITS = ("raw", "scale")


@dataclass(frozen=True, order=True)
class Cell:
    """One coordinate of the grid: its episodes share everything but their seed."""

    task: str
    victim: str
    attacker: str
    shield: str
    eps: float
    attack_rate: float
    schedule: str
    max_episode_steps: int = 0  # 0: the task's own limit
    burst_length: float = 10.0
    eps_unit: str = "raw"

    @property
    def key(self) -> str:
        unit = "" if self.eps_unit == "raw" else f"|unit={self.eps_unit}"
        return (
            f"{self.task}|{self.victim}|{self.attacker}|{self.shield}|eps={self.eps:g}{unit}|rate={self.attack_rate:g}"
            f"|{self.schedule}|T={self.max_episode_steps}|burst={self.burst_length:g}"
        )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Tournament:
    name: str
    episodes: int
    seed: int
    cells: tuple[Cell, ...]
    source: str = ""

    def episode_seeds(self) -> list[int]:
        return [SEED_STRIDE * self.seed + i for i in range(self.episodes)]

    def size_warning(self) -> str | None:
        """A line to print before a grid this large starts (``None`` for one of ordinary size)."""
        total = len(self.cells) * self.episodes
        if total <= LARGE_GRID:
            return None
        return (f"warning: tournament {self.name} has {len(self.cells)} cells x {self.episodes} episodes = {total} "
                "episodes; at a few seconds an episode that is days of CPU time (Ctrl-C keeps what is played)")


def _type_name(kind: Any) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {str: "a string", int: "an integer", float: "a number", list: "a list", dict: "a table"}
    return " or ".join(names[k] for k in kinds)


def _check_type(field: str, value: Any, kind: Any) -> None:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        ok = True
    if not ok:
        raise ConfigError(f"{field}: expected {_type_name(kind)}, got {type(value).__name__} {value!r}")


def _str_list(field: str, values: list[Any]) -> list[str]:
    if not values:
        raise ConfigError(f"{field}: expected a non-empty list, got []")
    for i, v in enumerate(values):
        _check_type(f"{field}[{i}]", v, str)
    return list(values)


def _number(field: str, v: Any, lo: float, hi: float | None) -> float:
    """A finite number in [lo, hi] (NaN and infinities refused: they cannot be a store's key)."""
    _check_type(field, v, (int, float))
    if not (math.isfinite(v) and v >= lo and (hi is None or v <= hi)):
        rng = f"a finite number >= {lo:g}" if hi is None else f"a number in [{lo:g}, {hi:g}]"
        raise ConfigError(f"{field}: expected {rng}, got {v!r}")
    return float(v)


def _num_list(field: str, values: list[Any], lo: float, hi: float | None) -> list[float]:
    if not values:
        raise ConfigError(f"{field}: expected a non-empty list, got []")
    return [_number(f"{field}[{i}]", v, lo, hi) for i, v in enumerate(values)]


def _check_victim(field: str, name: str, task: str, eps_unit: str = "raw") -> None:
    import json

    from osrl_arena.victims import policies_dir

    card = policies_dir() / f"{name}.json"
    if not card.exists() or not any((policies_dir() / f"{name}{ext}").exists() for ext in (".zip", ".model")):
        raise ConfigError(
            f"{field}: no shipped victim {name!r} ({card} or its .zip / .model is missing); ship one with "
            "`osrl-arena ship-victim` (or `import-victim`) or pick one of policies/*.json"
        )
    data = json.loads(card.read_text())
    card_task = data.get("task")
    if card_task != task:
        raise ConfigError(f"{field}: victim {name!r} was made for task {card_task}, not for this block's task {task}")
    if eps_unit == "scale" and not isinstance(data.get("obs_scale"), list):
        raise ConfigError(
            f"{field}: eps_unit 'scale' needs the victim's fixed per-feature scale, but the card of {name!r} has no "
            "obs_scale; use eps_unit 'raw' for it"
        )
    from osrl_arena.victims import load_victim

    try:
        load_victim(name)  # the file itself: its sha256 against the card, its shapes against the task
    except (ArenaError, FileNotFoundError) as err:
        raise ConfigError(f"{field}: {err}") from err


def _check_attacker(field: str, name: str, task: str) -> None:
    from osrl_arena.agents import is_mixture, parse_mixture
    from osrl_arena.attacks.registry import ATTACKER_NAMES

    if is_mixture(name):
        for member, _ in parse_mixture(name):
            _check_attacker(f"{field} (member {member!r})", member, task)
        return
    if name.startswith("learned:"):
        path = Path(name[len("learned:") :])
        if not path.is_file():
            raise ConfigError(f"{field}: learned attacker file {str(path)!r} does not exist (or is not a file)")
        _check_learned(field, str(path), task)
        return
    if name not in ATTACKER_NAMES:
        import difflib

        close = difflib.get_close_matches(name, ATTACKER_NAMES, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"{field}: unknown attacker {name!r}: expected one of {', '.join(ATTACKER_NAMES)}{hint}")


def _check_learned(field: str, path: str, task: str) -> None:
    """Load a learned attacker (tensors only) and check it against the task's attacker role, before any row."""
    from osrl_arena.attacks.learned import check_policy, load_policy
    from osrl_arena.env.arena import ArenaEnv

    try:
        policy, history, method = load_policy(path)
        arena = ArenaEnv(task=task, eps=0.0)
        try:
            check_policy(policy, history, method, arena.spec)
        finally:
            arena.close()
    except (ArenaError, FileNotFoundError) as err:
        raise ConfigError(f"{field}: {err}") from err


def _check_shield(field: str, preset: str, victim: str, task: str) -> None:
    from osrl_arena.shields.presets import make_shield

    try:
        shield = make_shield(preset, victim)  # loads (and checks) the dynamics model or the learned policy
        if "learned:" in preset:  # a learned shield, or a mixture with one
            from osrl_arena.env.arena import ArenaEnv

            arena = ArenaEnv(task=task, eps=0.0)
            try:
                shield.setup(arena.spec)  # its shapes against the task
            finally:
                arena.close()
    except (ArenaError, FileNotFoundError) as err:
        raise ConfigError(f"{field}: {err}") from err


def parse(data: dict[str, Any], source: str = "", check_artifacts: bool = True) -> Tournament:
    """Validate a parsed TOML document and expand its grid."""
    for key in data:
        if key not in _TOP:
            raise ConfigError(f"{key}: unknown top-level field; expected one of {', '.join(_TOP)}")
    for key, kind in _TOP.items():
        if key in data:
            _check_type(key, data[key], kind)
    for key in ("name", "block"):
        if key not in data:
            raise ConfigError(f"{key}: required field missing")
    episodes = data.get("episodes", 10)
    if not 1 <= episodes <= SEED_STRIDE:
        raise ConfigError(f"episodes: expected an integer in [1, {SEED_STRIDE}] (per cell), got {episodes}")
    seed = data.get("seed", 0)
    top = (MAX_SEED - episodes) // SEED_STRIDE
    if not 0 <= seed <= top:
        raise ConfigError(
            f"seed: expected an integer in [0, {top}] (episode i has seed {SEED_STRIDE} * seed + i, which must fit "
            f"in 63 bits), got {seed}"
        )
    if not data["block"]:
        raise ConfigError("block: expected at least one [[block]] table, got none (an empty grid plays nothing)")
    cells: dict[str, Cell] = {}
    for b, block in enumerate(data["block"]):
        where = f"block[{b}]"
        _check_type(where, block, dict)  # type: ignore[arg-type]
        for key in block:
            if key not in _BLOCK:
                raise ConfigError(f"{where}.{key}: unknown field; expected one of {', '.join(_BLOCK)}")
        for key, kind in _BLOCK.items():
            if key in block:
                _check_type(f"{where}.{key}", block[key], kind)
        for key in ("task", "attackers", "eps", "attack_rates"):
            if key not in block:
                raise ConfigError(f"{where}.{key}: required field missing")
        task = block["task"]
        try:
            spec = get_task(task)
        except ArenaError as err:
            raise ConfigError(f"{where}.task: {err}") from err
        if "defenders" in block:
            if "victims" in block or "shields" in block:
                raise ConfigError(f"{where}.defenders: give either defenders or victims and shields, not both")
            pairs = []
            for i, pair in enumerate(block["defenders"]):
                if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(x, str) for x in pair)):
                    raise ConfigError(f"{where}.defenders[{i}]: expected [victim, shield], got {pair!r}")
                pairs.append((pair[0], pair[1]))
        else:
            for key in ("victims", "shields"):
                if key not in block:
                    raise ConfigError(f"{where}.{key}: required field missing (or give defenders)")
            victims = _str_list(f"{where}.victims", block["victims"])
            shields = _str_list(f"{where}.shields", block["shields"])
            pairs = [(v, s) for v in victims for s in shields]
        attackers = _str_list(f"{where}.attackers", block["attackers"])
        if block["eps"] == "paper":
            eps_levels = list(spec.paper_eps)
        elif isinstance(block["eps"], str):
            raise ConfigError(f"{where}.eps: expected a list of numbers or \"paper\", got {block['eps']!r}")
        else:
            eps_levels = _num_list(f"{where}.eps", block["eps"], 0.0, None)
        rates = _num_list(f"{where}.attack_rates", block["attack_rates"], 0.0, 1.0)
        schedules = _str_list(f"{where}.schedules", block.get("schedules", ["bernoulli"]))
        for i, s in enumerate(schedules):
            if s not in SCHEDULES:
                raise ConfigError(f"{where}.schedules[{i}]: unknown schedule {s!r}; expected one of {', '.join(SCHEDULES)}")
        max_steps = block.get("max_episode_steps", 0)
        if "max_episode_steps" in block and max_steps < 1:
            raise ConfigError(f"{where}.max_episode_steps: expected an integer >= 1 (or leave it out for the "
                              f"task's own limit), got {max_steps}")
        eps_unit = block.get("eps_unit", "raw")
        if eps_unit not in EPS_UNITS:
            raise ConfigError(f"{where}.eps_unit: expected one of {', '.join(EPS_UNITS)}, got {eps_unit!r}")
        burst = _number(f"{where}.burst_length", block.get("burst_length", 10.0), 1.0, None)
        for i, a in enumerate(attackers):
            _check_attacker(f"{where}.attackers[{i}]", a, task)
        if check_artifacts:
            for i, (v, s) in enumerate(pairs):
                field = f"{where}.defenders[{i}]" if "defenders" in block else f"{where}.victims"
                _check_victim(field, v, task, eps_unit)
                _check_shield(field.replace("victims", "shields") + f" ({v}, {s})", s, v, task)
        for v, s in pairs:
            for e in eps_levels:
                for a in attackers:
                    for r in rates:
                        for sched in schedules:
                            clean = a == "none" or r == 0.0
                            cell = Cell(
                                task, v, "none" if clean else a, s, e, 0.0 if clean else r,
                                schedules[0] if clean else sched, max_steps, burst, eps_unit,
                            )
                            cells.setdefault(cell.key, cell)
    return Tournament(name=data["name"], episodes=episodes, seed=seed, cells=tuple(cells.values()), source=source)


def load(source: str | Path | None = None, preset: str | None = None, check_artifacts: bool = True) -> Tournament:
    """Load a tournament from a TOML file or a packaged preset (``quick``, ``paper``)."""
    if (source is None) == (preset is None):
        raise ConfigError("give a tournament CONFIG file or --preset NAME (one of them)")
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"--preset: unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
        text = resources.files("osrl_arena").joinpath("presets", f"{preset}.toml").read_text()
        where = f"preset {preset}"
    else:
        path = Path(source)  # type: ignore[arg-type]
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist")
        text, where = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{where} is not valid TOML: {err}") from err
    return parse(data, source=where, check_artifacts=check_artifacts)
