"""``osrl-arena psro``: grow an attacker population by best responses to the defence mixture (PSRO).

    osrl-arena psro experiments/psro/invertedpendulum.toml --run runs/psro/ip

Policy-Space Response Oracles (Lanctot et al. 2017) for the arena's zero-sum game, with the defences fixed
and the attacker population growing. Each iteration ``k``:

1. play every attacker of the population against every shield into the run's results store (a tournament:
   cells already played are skipped);
2. solve the zero-sum game on the mean returns (exact LP, :func:`osrl_arena.leaderboard.metrics.solve_zero_sum`):
   the game value and the shields' equilibrium mixture ``sigma_k``;
3. train a best response: a PPO attacker (``train-attacker``'s harness, checkpointed) against the mixed
   defence ``mix(sigma_k)`` (:class:`osrl_arena.agents.Mixture`: each training episode meets one
   shield, drawn by weight);
4. ship it, with its card, into ``RUN/attackers/`` and add it to the population.

After the last iteration the grown population is played once more and its game solved. ``RUN/games.json``
records every iteration's game (value, both mixtures) and what the new best response does against the mixture
it was trained for: ``br_vs_mixture`` is its mean return against ``sigma_k`` over the shields' cells, and
``gain`` = value - br_vs_mixture how far it pushes the mixture below the game value (PSRO has converged, up to
the oracle's and the episodes' noise, when no best response gains).

Running the same command again resumes: the store skips played cells, a training run resumes from its
checkpoint, a shipped best response is not trained again. ``--iterations`` can be raised on a later run to go on.

Config (TOML)::

    name = "psro-ip"                                 # the tournament name in the store
    victim = "zhang2020-ddpg-invertedpendulum"       # the fixed victim
    task = "InvertedPendulum-v5"                     # optional: the victim card's
    eps = 0.3                                        # in eps_unit
    eps_unit = "scale"                               # raw or scale (SA_DDPG's units)
    shields = ["passthrough", "osrl-paper-v2", "osrl-drift"]
    attackers = ["none", "sa-critic", "shield-aware"]  # the initial population
    episodes = 50                                    # per cell
    iterations = 3
    seed = 0
    attack_rate = 1.0                                # optional
    max_episode_steps = 1000                         # optional
    ship_episodes = 20                               # optional: each card's evaluation
    [train]                                          # RoleTrainConfig fields for every best response
    timesteps = 100000
    method = "paad"                                  # optional: PA-AD directors as best responses
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from osrl_arena.errors import ConfigError

_TOP = {
    "name": str, "victim": str, "task": str, "eps": (int, float), "eps_unit": str, "shields": list, "attackers": list,
    "episodes": int, "iterations": int, "seed": int, "attack_rate": (int, float), "max_episode_steps": int,
    "ship_episodes": int, "train": dict,
}
#: RoleTrainConfig fields the loop sets itself (the rest may come from [train]).
_SET_BY_LOOP = ("victim", "shield", "task", "eps", "eps_unit", "attack_rate", "max_episode_steps", "seed")


def load_config(path: str | Path) -> dict[str, Any]:
    """Read and check a PSRO config; returns it with defaults filled in."""
    from osrl_arena.attacks.training import RoleTrainConfig

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p} is not valid TOML: {err}") from err
    for key, value in data.items():
        if key not in _TOP:
            raise ConfigError(f"{p}: {key}: unknown field; expected one of {', '.join(_TOP)}")
        if not isinstance(value, _TOP[key]) or isinstance(value, bool):
            raise ConfigError(f"{p}: {key}: expected {getattr(_TOP[key], '__name__', 'a number')}, got {value!r}")
    for key in ("name", "victim", "eps", "shields", "attackers"):
        if key not in data:
            raise ConfigError(f"{p}: {key}: required field missing")
    cfg = {"task": None, "eps_unit": "raw", "episodes": 20, "iterations": 3, "seed": 0, "attack_rate": 1.0,
           "max_episode_steps": None, "ship_episodes": 20, "train": {}, **data}
    for key in ("shields", "attackers"):
        if not cfg[key] or not all(isinstance(x, str) for x in cfg[key]) or len(set(cfg[key])) != len(cfg[key]):
            raise ConfigError(f"{p}: {key}: expected a non-empty list of distinct names, got {cfg[key]!r}")
    if any(s.startswith("mix(") for s in cfg["shields"]):
        raise ConfigError(f"{p}: shields: list pure shields; the loop mixes them itself")
    for key in ("episodes", "iterations", "ship_episodes"):
        if cfg[key] < (0 if key == "iterations" else 1):
            raise ConfigError(f"{p}: {key}: expected an integer >= {0 if key == 'iterations' else 1}, got {cfg[key]}")
    known = {f.name for f in dataclasses.fields(RoleTrainConfig)}
    for key in cfg["train"]:
        if key not in known or key in _SET_BY_LOOP:
            allowed = sorted(known - set(_SET_BY_LOOP))
            raise ConfigError(f"{p}: train.{key}: not a field the loop lets [train] set; expected one of {', '.join(allowed)}")
    if not cfg["eps"] > 0:
        raise ConfigError(f"{p}: eps: expected a number > 0, got {cfg['eps']}")
    try:  # the [train] values, checked now rather than after the first tournament
        RoleTrainConfig(victim=cfg["victim"], eps_unit=cfg["eps_unit"], **cfg["train"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{p}: [train] or eps_unit: {err}") from err
    return cfg


def tournament_of(cfg: dict[str, Any], attackers: list[str]) -> Any:
    """The tournament of ``attackers`` x the config's shields (its artifacts checked)."""
    from osrl_arena.tournament.config import parse

    block: dict[str, Any] = {"victims": [cfg["victim"]], "shields": cfg["shields"], "attackers": attackers,
                             "eps": [float(cfg["eps"])], "eps_unit": cfg["eps_unit"],
                             "attack_rates": [float(cfg["attack_rate"])]}
    if cfg["task"]:
        block["task"] = cfg["task"]
    else:
        from osrl_arena.victims.builtin import resolve_victim

        block["task"] = resolve_victim(cfg["victim"])[1]
    if cfg["max_episode_steps"]:
        block["max_episode_steps"] = cfg["max_episode_steps"]
    return parse({"name": cfg["name"], "episodes": cfg["episodes"], "seed": cfg["seed"], "block": [block]})


def payoffs(rows: Any, cfg: dict[str, Any], attackers: list[str]) -> Any:
    """The (attackers x shields) DataFrame of mean victim returns of the run's tournament in ``rows``."""
    rows = rows[(rows["tournament"] == cfg["name"]) & rows["attacker"].isin(attackers) & rows["shield"].isin(cfg["shields"])]
    A = rows.groupby(["attacker", "shield"])["return"].mean().unstack("shield")
    return A.reindex(index=attackers, columns=cfg["shields"])


def games_of(rows: Any, cfg: dict[str, Any], best_responses: list[str]) -> list[dict[str, Any]]:
    """Every iteration's game, from the episode ``rows``: iteration ``k`` is the game of the initial attackers
    and ``best_responses[:k]`` against the shields. Each record holds the population, the game value, both
    equilibrium mixtures and the mean payoffs; where iteration ``k``'s best response has been played, also
    ``best_response``, the ``defence`` it was trained against (the mixture of iteration ``k``), its mean return
    against that mixture (``br_vs_mixture``) and ``gain`` = value - br_vs_mixture."""
    from osrl_arena.leaderboard.metrics import solve_zero_sum
    from osrl_arena.agents import mixture_spec

    games: list[dict[str, Any]] = []
    for k in range(len(best_responses) + 1):
        population = list(cfg["attackers"]) + list(best_responses[:k])
        A = payoffs(rows, cfg, population)
        if A.isna().to_numpy().any():
            break  # this population has not been played to the end yet
        value, att_mix, shield_mix = solve_zero_sum(A)
        if games:
            prev = games[-1]
            sigma = np.array([prev["shield_mix"][s] for s in cfg["shields"]])
            vs = float(A.loc[prev["best_response"]].to_numpy() @ sigma)
            prev.update(br_vs_mixture=vs, gain=prev["value"] - vs)
        record: dict[str, Any] = {
            "iteration": k, "attackers": population, "value": float(value),
            "shield_mix": {s: float(w) for s, w in shield_mix.items()},
            "attacker_mix": {a: float(w) for a, w in att_mix.items()},
            "payoffs": {a: {s: float(A.loc[a, s]) for s in cfg["shields"]} for a in population},
            "defence": mixture_spec(dict(shield_mix)),
        }
        if k < len(best_responses):
            record["best_response"] = best_responses[k]
        games.append(record)
    return games


def best_response_name(cfg: dict[str, Any], k: int) -> str:
    return f"{cfg['name']}-br{k}"


def run_psro(cfg: dict[str, Any], run: Path, workers: int | None = None, progress: bool = True,
             log: Any = print) -> list[dict[str, Any]]:
    """Run (or resume) the loop of ``cfg`` in folder ``run``; returns the records of ``RUN/games.json``."""
    from osrl_arena.attacks.training import RoleTrainConfig, ship_role, train_role
    from osrl_arena.leaderboard.io import load_episodes
    from osrl_arena.tournament.runner import run_tournament

    run.mkdir(parents=True, exist_ok=True)
    saved = run / "psro.json"
    mine = {k: v for k, v in cfg.items() if k != "iterations"}
    if saved.is_file():
        old = {k: v for k, v in json.loads(saved.read_text()).items() if k != "iterations"}
        if old != mine:
            diff = sorted(k for k in set(old) | set(mine) if old.get(k) != mine.get(k))
            raise ConfigError(f"{run} holds a PSRO run with another config (fields {', '.join(diff)} differ); use a new "
                              "--run folder (only iterations may change between runs)")
    saved.write_text(json.dumps(cfg, indent=1) + "\n")
    db, shipped = run / "results.db", run / "attackers"
    best_responses: list[str] = []
    games: list[dict[str, Any]] = []
    for k in range(cfg["iterations"] + 1):
        population = list(cfg["attackers"]) + best_responses
        summary = run_tournament(tournament_of(cfg, population), str(db), workers=workers, progress=progress)
        log(f"[psro {cfg['name']}] iteration {k}: {len(population)} attackers x {len(cfg['shields'])} shields, "
            f"{summary['cells_played']} cells played ({summary['cells_skipped']} already in {db})")
        games = games_of(load_episodes(db), cfg, best_responses)
        (run / "games.json").write_text(json.dumps(games, indent=1) + "\n")
        game = games[-1]
        log(f"[psro {cfg['name']}] iteration {k}: game value {game['value']:.2f}; shield mix "
            + ", ".join(f"{s} {w:.2f}" for s, w in game["shield_mix"].items() if w > 0))
        if k == cfg["iterations"]:
            break
        name = best_response_name(cfg, k)
        zip_path = shipped / f"{name}.zip"
        defence = game["defence"]
        if (shipped / f"{name}.json").is_file() and zip_path.is_file():
            log(f"[psro {cfg['name']}] iteration {k}: best response {name} already shipped")
        else:
            fields = {**cfg["train"], "victim": cfg["victim"], "shield": defence, "task": cfg["task"],
                      "eps": float(cfg["eps"]), "eps_unit": cfg["eps_unit"], "attack_rate": float(cfg["attack_rate"]),
                      "max_episode_steps": cfg["max_episode_steps"], "seed": cfg["seed"] + k}
            if "net_arch" in fields:
                fields["net_arch"] = list(fields["net_arch"])
            log(f"[psro {cfg['name']}] iteration {k}: training best response {name} against {defence}")
            train_role(RoleTrainConfig(**fields), run / f"br{k}")
            ship_role(run / f"br{k}", name, episodes=cfg["ship_episodes"], policies=shipped, overwrite=True,
                          notes=f"PSRO iteration {k} of {cfg['name']}: a best response to {defence}")
        best_responses.append(f"learned:{zip_path}")
    return games


def _run(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    cfg = load_config(args.config)
    if args.iterations is not None:
        if args.iterations < 0:
            raise ValueError(f"--iterations must be >= 0, got {args.iterations}")
        cfg["iterations"] = args.iterations
    games = run_psro(cfg, Path(args.run_dir), workers=args.workers, progress=not args.no_progress,
                     log=lambda m: print(m, file=sys.stderr, flush=True))
    for g in games:
        extra = f", best response gains {g['gain']:.2f} against it" if "gain" in g else ""
        print(f"iteration {g['iteration']}: {len(g['attackers'])} attackers, value {g['value']:.2f}{extra}")
    print(f"games: {Path(args.run_dir) / 'games.json'}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "psro", help="grow an attacker population by PPO best responses to the shields' equilibrium mixture",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("config", help="PSRO TOML config (see the module docstring of osrl_arena.cli.psro)")
    p.add_argument("--run", dest="run_dir", metavar="RUN", required=True, help="run folder: results store, training runs, shipped best responses")
    p.add_argument("--iterations", type=int, default=None, help="override the config's iterations (raise it to go on)")
    p.add_argument("--workers", type=int, default=None, help="tournament worker processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=_run)


__all__ = ["best_response_name", "games_of", "load_config", "payoffs", "run_psro", "tournament_of"]
