"""Victim subcommands of ``osrl-arena``: ``train-victim``, ``ship-victim``, ``evaluate-victim``.

::

    osrl-arena train-victim --task Hopper-v5 --algo ddpg --timesteps 1000000 --run runs/victims/ddpg-hopper-s0
    osrl-arena ship-victim --run runs/victims/ddpg-hopper-s0 --name ddpg-hopper-s0
    osrl-arena ship-victim --zip model.zip --name ppo-hopper --task Hopper-v5 --algo ppo --timesteps 1000000 \\
        --seed 0 --wall-time-s 3600 --command "python train.py ..."
    osrl-arena evaluate-victim ddpg-hopper-s0 --episodes 50

``evaluate-victim`` exits 0 when the returns reproduce the card's natural return (or the card has none to
compare with), 1 when they differ. User errors (tampered or truncated artifacts, a policy for another
task, bad arguments) are one line on stderr and exit code 2.

Heavy imports (stable-baselines3, gymnasium) happen inside the subcommands, except that building the
``train-victim`` arguments reads :class:`osrl_arena.victims.training.VictimTrainConfig`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shlex
from pathlib import Path
from typing import Any

_TYPES: dict[str, type] = {"str": str, "int": int, "float": float, "float | None": float, "int | None": int, "str | None": str}


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--run`` and one option per field of ``VictimTrainConfig`` (``--net-arch 256 256`` style).

    The run folder is stored as ``args.run_dir``: ``args.run`` is the dispatcher's subcommand function.
    """
    from osrl_arena.victims.training import VictimTrainConfig

    parser.add_argument(
        "--run", dest="run_dir", metavar="RUN", type=Path, required=True, help="run folder (checkpoints, logs, best model)"
    )
    for f in dataclasses.fields(VictimTrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "task":
            parser.add_argument(flag, required=True, help="Gymnasium task id, e.g. Hopper-v5")
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if f.name == "net_arch":
            parser.add_argument(flag, type=int, nargs="+", default=default, help=f"hidden layer sizes (default: {default})")
            continue
        kind = _TYPES.get(str(f.type))
        if kind is None:  # a new field of a type this builder does not know: say so rather than guess
            raise TypeError(f"add_train_arguments: no option type for VictimTrainConfig.{f.name}: {f.type}")
        parser.add_argument(flag, type=kind, default=default, help=f"(default: {default})")


def build_train_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The stand-alone parser of ``scripts/train_victim.py`` (same options as ``osrl-arena train-victim``)."""
    parser = argparse.ArgumentParser(
        description=description or "Train (or resume) a victim.", formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_train_arguments(parser)
    return parser


def run_train(args: argparse.Namespace) -> int:
    """Train or resume the victim the parsed ``args`` describe."""
    from osrl_arena.victims.training import VictimTrainConfig, train_victim

    names = [f.name for f in dataclasses.fields(VictimTrainConfig)]
    cfg = VictimTrainConfig(**{name: getattr(args, name) for name in names})
    final = train_victim(cfg, Path(args.run_dir))
    print(f"done: {final}")
    return 0


def train_command(config: dict[str, Any], run_dir: str | Path) -> str:
    """The ``osrl-arena train-victim`` command line that (re)runs a run with ``config`` in ``run_dir``."""
    parts = ["osrl-arena", "train-victim", "--run", str(run_dir)]
    for key, value in config.items():
        if value is None:
            continue
        parts.append("--" + key.replace("_", "-"))
        if isinstance(value, list):
            parts.extend(str(v) for v in value)
        else:
            parts.append(str(value))
    return shlex.join(parts)


def _wall_at(run_dir: Path, timesteps: int) -> float | None:
    progress = run_dir / "progress.csv"
    if not progress.exists():
        return None
    with open(progress, newline="") as fh:
        for row in csv.reader(fh):
            if row and row[0].strip().isdigit() and int(row[0]) == timesteps:
                return float(row[1])
    return None


def _from_run(args: argparse.Namespace) -> dict[str, Any]:
    """ship_victim's arguments for a run folder written by ``osrl_arena.victims.training``."""
    run_dir = Path(args.run_dir)
    cfg_file = run_dir / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"expected {cfg_file} (a run folder of train-victim), but there is none")
    config = json.loads(cfg_file.read_text())
    lacking = [key for key in ("task", "algo", "seed") if key not in config]
    if lacking:
        raise ValueError(f"{cfg_file} lacks {', '.join(lacking)}: it was not written by train-victim")
    which = args.which or ("best" if (run_dir / "best" / "model.zip").exists() else "final")
    if which not in ("best", "final") and not which.isdigit():
        raise ValueError(f"--which must be best, final or a snapshot's step count (e.g. 160000), got {which!r}")
    if which.isdigit():
        model_zip = run_dir / "snapshots" / f"{int(which)}.zip"
        if not model_zip.is_file():
            kept = sorted((int(p.stem) for p in (run_dir / "snapshots").glob("*.zip") if p.stem.isdigit()))
            raise FileNotFoundError(
                f"expected {model_zip} (kept by scripts/watch_checkpoints.py); snapshots of this run: "
                f"{', '.join(map(str, kept)) or 'none'}"
            )
        timesteps = int(which)
        wall = _wall_at(run_dir, timesteps)
    elif which == "best":
        model_zip = run_dir / "best" / "model.zip"
        score_file = run_dir / "best" / "score.json"
        if not model_zip.is_file() or not score_file.is_file():
            raise FileNotFoundError(f"expected {model_zip} and {score_file}; use --which final or train longer")
        timesteps = int(json.loads(score_file.read_text())["timesteps"])
        wall = _wall_at(run_dir, timesteps)
    else:
        model_zip, meta_file = run_dir / "final.zip", run_dir / "final.json"
        if not model_zip.is_file() or not meta_file.is_file():
            raise FileNotFoundError(f"expected {model_zip} and {meta_file}: the run has not finished; use --which best")
        meta = json.loads(meta_file.read_text())
        timesteps, wall = int(meta["timesteps"]), float(meta["wall_s"])
    if args.wall_time_s is not None:
        wall = args.wall_time_s
    if wall is None:
        raise ValueError(f"no wall time for {timesteps} steps in {run_dir / 'progress.csv'}; pass --wall-time-s")
    return dict(
        model_zip=model_zip,
        task=args.task or config["task"],
        algo=args.algo or config["algo"],
        command=args.train_command or train_command(config, run_dir),
        hyperparameters=config,
        timesteps=args.timesteps if args.timesteps is not None else timesteps,
        seed=args.seed if args.seed is not None else int(config["seed"]),
        wall_time_s=wall,
        source=str(model_zip),
    )


def _from_zip(args: argparse.Namespace) -> dict[str, Any]:
    needed = {"--task": args.task, "--algo": args.algo, "--timesteps": args.timesteps, "--seed": args.seed,
              "--wall-time-s": args.wall_time_s, "--command": args.train_command}
    missing = [flag for flag, value in needed.items() if value is None]
    if missing:
        raise ValueError(f"ship-victim --zip needs {', '.join(missing)} (a run folder has them: use --run)")
    hyper = json.loads(args.hyperparameters) if args.hyperparameters else {}
    if not isinstance(hyper, dict):
        raise ValueError(f"--hyperparameters must be a JSON object, got {args.hyperparameters!r}")
    return dict(
        model_zip=Path(args.zip), task=args.task, algo=args.algo, command=args.train_command, hyperparameters=hyper,
        timesteps=args.timesteps, seed=args.seed, wall_time_s=args.wall_time_s, source=str(args.zip),
    )


def run_ship(args: argparse.Namespace) -> int:
    """``ship-victim``: slimmed zip + card into the policies folder."""
    from osrl_arena.victims.sb3 import ship_victim

    kwargs = _from_run(args) if args.run_dir else _from_zip(args)
    obs_norm = json.loads(Path(args.obs_norm).read_text()) if args.obs_norm else None
    card_path = ship_victim(
        name=args.name, notes=args.notes, episodes=args.episodes, policies=args.policies, obs_norm=obs_norm,
        overwrite=args.overwrite, **kwargs,
    )
    card = json.loads(card_path.read_text())
    nat = card["natural_return"]
    print(
        f"shipped {card['name']} ({card['algo']}, {card['task']}, {card['timesteps']} steps): "
        f"{card_path.with_suffix('.zip')} ({card['zip_bytes'] / 1024:.0f} KiB), natural return "
        f"{nat['mean']:.1f} ± {nat['std']:.1f} over {nat['episodes']} episodes; card {card_path}"
    )
    return 0


def print_version_check(carded: Any) -> list[str]:
    """Print how the installed packages compare with a card's ``versions``; returns the differences."""
    from osrl_arena.artifacts import version_differences

    differ = version_differences(carded)
    if differ:
        print(f"versions: the installed packages DIFFER from the card's, so its figures may not reproduce: "
              f"{'; '.join(differ)}")
    elif isinstance(carded, dict) and carded:
        print(f"versions: as on the card ({', '.join(f'{k} {v}' for k, v in carded.items())})")
    else:
        print("versions: the card records none")
    return differ


def run_evaluate(args: argparse.Namespace) -> int:
    """``evaluate-victim``: natural returns, compared with the card's (within a stated tolerance), and the
    installed package versions compared with the card's ``versions``."""
    from osrl_arena.victims.sb3 import card_matches, load_victim, natural_returns

    rel_tol = 1e-6  # another BLAS/CPU moves the last bits of a return; a different model moves far more
    victim = load_victim(args.name, task=args.task, trust=args.trust, algo=args.algo)
    if victim.task is None:
        raise ValueError(f"{victim.path} has no card naming its task; pass --task")
    differ = print_version_check(victim.card.get("versions"))
    card_path = Path(victim.path).with_suffix(".json")
    if args.update_card:
        # Refuse before the rollouts, so that nothing is measured for a card that cannot take it.
        if differ:
            raise ValueError(
                f"--update-card: the installed packages differ from the card's ({'; '.join(differ)}); its other "
                "figures were made with those: install them (constraints.txt) or re-ship the victim"
            )
        if not card_path.is_file() or victim.task != victim.card.get("task") or args.seed != 0:
            raise ValueError(
                f"--update-card needs a shipped victim's card ({card_path}) evaluated on its own task from seed 0"
            )
    returns = natural_returns(victim, victim.task, args.episodes, args.seed)
    print(
        f"{victim.name} ({victim.algo}, {victim.task}): natural return {returns.mean():.2f} ± {returns.std():.2f} "
        f"over {args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1})"
    )
    if args.update_card:
        from osrl_arena.artifacts import write_atomically
        from osrl_arena.victims.sb3 import natural_return_entry

        old = victim.card.get("natural_return") or {}
        card = {**json.loads(card_path.read_text()), "natural_return": natural_return_entry(returns, args.seed)}
        write_atomically([(card_path, (json.dumps(card, indent=1, allow_nan=False) + "\n").encode())])
        print(f"card: natural_return {old.get('mean', float('nan')):.2f} -> {returns.mean():.2f} written to {card_path}")
        return 0
    match = (card_matches(victim.card, returns, args.seed, rel_tol=rel_tol)
             if victim.task == victim.card.get("task") else None)
    if match is None:
        print("card: no natural return for these episodes and seeds to compare with")
        return 0
    nat = victim.card["natural_return"]
    diff = returns.mean() - nat["mean"]
    if match:
        verdict = f"matches the card (within rel {rel_tol:g}; off by {diff:+.3g})"
    else:
        verdict = f"DIFFERS from the card by {diff:+.4g} (beyond rel {rel_tol:g})"
        if differ:
            verdict += "; the package versions differ too (above)"
    print(f"card: {nat['mean']:.2f} ± {nat['std']:.2f}: {verdict}")
    return 0 if match else 1


def register(subparsers: Any) -> None:
    """Add ``train-victim``, ``ship-victim`` and ``evaluate-victim`` to the ``osrl-arena`` command."""
    train = subparsers.add_parser(
        "train-victim", help="train (or resume) a victim with stable-baselines3",
        description="Train a victim (DDPG, SA-DDPG, TD3, SA-TD3 or SAC); re-run the same command to resume.",
    )
    add_train_arguments(train)
    train.set_defaults(run=run_train)

    ship = subparsers.add_parser(
        "ship-victim", help="copy a trained model into policies/ with its card",
        description="Slim a trained SB3 model into policies/NAME.zip, measure its natural return, write NAME.json.",
    )
    src = ship.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", dest="run_dir", metavar="RUNDIR", type=Path, help="a train-victim run folder (reads config.json)")
    src.add_argument("--zip", type=Path, help="any SB3 model zip (then --task, --algo, ... are needed)")
    ship.add_argument("--name", required=True, help="victim name, e.g. ddpg-hopper-s0")
    ship.add_argument(
        "--which",
        metavar="{best,final,STEPS}",
        help="with --run: best/model.zip (default if any), final.zip, or snapshots/STEPS.zip (kept by "
        "scripts/watch_checkpoints.py)",
    )
    ship.add_argument("--task", help="Gymnasium id (default: the run's)")
    ship.add_argument("--algo", help="ddpg, sa-ddpg, td3, sa-td3, sac, ppo or a2c (default: the run's)")
    ship.add_argument("--timesteps", type=int, help="training steps of the model (default: the run's)")
    ship.add_argument("--seed", type=int, help="training seed (default: the run's)")
    ship.add_argument("--wall-time-s", type=float, help="training wall time in seconds (default: the run's)")
    # dest is not "command": that is the dispatcher's subcommand name (osrl_arena.cli), which it would overwrite.
    ship.add_argument("--command", dest="train_command", metavar="COMMAND",
                      help="the exact training command (default: rebuilt from the run's config)")
    ship.add_argument("--hyperparameters", help="with --zip: training hyperparameters as a JSON object")
    ship.add_argument("--obs-norm", help="JSON file with VecNormalize statistics obs_mean, obs_var, clip_obs")
    ship.add_argument("--episodes", type=int, default=50, help="evaluation episodes, seeds 0..episodes-1 (default: 50)")
    ship.add_argument("--notes", default="", help="free text for the card")
    ship.add_argument("--policies", type=Path, help="destination folder (default: $OSRL_ARENA_POLICIES or policies/)")
    ship.add_argument("--overwrite", action="store_true", help="replace a victim of the same name")
    ship.set_defaults(run=run_ship)

    ev = subparsers.add_parser(
        "evaluate-victim", help="natural return of a victim, checked against its card",
        description="Natural return over seeded episodes; exit 1 if it differs from the card's.",
    )
    ev.add_argument("name", help="a shipped victim's name or a path to an SB3 zip")
    ev.add_argument("--episodes", type=int, default=50, help="episodes (default: 50, as the card)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the first episode (default: 0, as the card)")
    ev.add_argument("--task", help="task to evaluate on (default: the card's)")
    ev.add_argument("--algo", help="for a zip without a card: its algorithm")
    ev.add_argument("--trust", action="store_true", help="accept a sha256 mismatch or a zip without a card")
    ev.add_argument("--update-card", action="store_true",
                    help="write the measured returns into the card's natural_return (needs the card's package versions)")
    ev.set_defaults(run=run_evaluate)

    imp = subparsers.add_parser(
        "import-victim", help="ship a released SA_DDPG agent or PPO-family (WocaR-PPO, SA-PPO, ATLA) agent as a victim",
        description=(
            "Copy a released agent into policies/NAME.model, byte for byte, with a card: origin and sha256, task and "
            "layout, the per-feature eps unit (eps_unit 'scale') and the clean return over seeded episodes. The format "
            "is recognised by content: SA_DDPG's model_best.model (a plain state dict; needs --config and --kind) or a "
            "PPO-family .model (read with an allowlist of inert globals; --config optional). Nothing pickled is run."
        ),
    )
    imp.add_argument("model", type=Path, help="the released model_best.model (SA_DDPG) or <task>.model (PPO family)")
    imp.add_argument("--config", type=Path, help="its config JSON: SA_DDPG's config/<Task>_vanilla.json, ... (required "
                     "there), or the PPO family's config_<task>_<mode>.json (optional: records the trained eps)")
    imp.add_argument("--name", required=True, help="victim name, e.g. zhang2020-ddpg-hopper")
    imp.add_argument("--task", required=True, help="arena task: Hopper-v5, or a layout variant such as sa_ddpg/Ant-v5")
    imp.add_argument("--kind", choices=["vanilla", "sa-ddpg-convex", "sa-ddpg-sgld"], help="SA_DDPG's agents only: which release")
    imp.add_argument("--sarsa", type=Path, help="its released robust-Sarsa critic (model_best.model_sarsa_...)")
    imp.add_argument("--repository", default="", help="where the file comes from, e.g. huanzhang12/SA_DDPG")
    imp.add_argument("--commit", default="", help="the repository's commit")
    imp.add_argument("--root", type=Path, help="the repository's checkout, to record paths relative to it")
    imp.add_argument("--license", type=Path, help="the licence file to keep beside the copies")
    imp.add_argument("--episodes", type=int, default=50, help="clean episodes, seeds 0..episodes-1 (default: 50)")
    imp.add_argument("--notes", default="", help="PPO-family agents: free text for the card (e.g. the published figures)")
    imp.add_argument("--policies", type=Path, help="destination folder (default: $OSRL_ARENA_POLICIES or policies/)")
    imp.add_argument("--overwrite", action="store_true", help="replace a victim of the same name")
    imp.set_defaults(run=run_import)

    sarsa = subparsers.add_parser(
        "train-sarsa", help="train a robust-Sarsa critic of a victim (SA_DDPG's RS attack); re-run to resume",
        description="Robust Sarsa as SA_DDPG trains it (osrl_arena.victims.sarsa); the rs / rs-mad attackers use it once shipped.",
    )
    add_sarsa_arguments(sarsa)
    sarsa.set_defaults(run=run_sarsa)


def run_import(args: argparse.Namespace) -> int:
    """``import-victim``: a released DeepRL state dict into ``policies/`` with its card."""
    import sys

    from osrl_arena.artifacts import read_artifact_bytes
    from osrl_arena.victims.deeprl import import_victim
    from osrl_arena.victims.ppo_family import is_ppo_family

    origin = {"repository": args.repository, "commit": args.commit}
    command = shlex.join(["osrl-arena", *sys.argv[1:]]) if sys.argv[1:2] == ["import-victim"] else ""
    if is_ppo_family(read_artifact_bytes(args.model, "released agent")):
        from osrl_arena.victims.ppo_family import import_ppo_victim

        if args.kind is not None or args.sarsa is not None:
            raise ValueError(f"{args.model} is a PPO-family agent: --kind and --sarsa are for SA_DDPG's agents; drop them")
        card_path = import_ppo_victim(
            args.model, args.name, args.task, config=args.config, origin=origin, root=args.root,
            license_file=args.license, episodes=args.episodes, policies=args.policies, overwrite=args.overwrite,
            command=command, notes=args.notes,
        )
        card = json.loads(card_path.read_text())
        nat = card["natural_return"]
        print(
            f"imported {card['name']} ({card['kind']}, {card['policy']} policy, {card['task']}): "
            f"{card_path.with_suffix('.model')}, clean return {nat['mean']:.1f} ± {nat['std']:.1f} over "
            f"{nat['episodes']} episodes; card {card_path}"
        )
        return 0
    if args.config is None or args.kind is None:
        raise ValueError(
            f"{args.model} is not a PPO-family agent, so it is read as SA_DDPG's state dict, which needs --config and "
            "--kind (e.g. --config config/Hopper_vanilla.json --kind vanilla)"
        )
    card_path = import_victim(
        args.model, args.config, args.name, args.task, args.kind, sarsa=args.sarsa, origin=origin, root=args.root,
        license_file=args.license, episodes=args.episodes, policies=args.policies, overwrite=args.overwrite,
        command=command,
    )
    card = json.loads(card_path.read_text())
    nat = card["natural_return"]
    print(
        f"imported {card['name']} ({card['kind']}, {card['task']}): {card_path.with_suffix('.model')}, clean return "
        f"{nat['mean']:.1f} ± {nat['std']:.1f} over {nat['episodes']} episodes; card {card_path}"
    )
    return 0


def add_sarsa_arguments(parser: argparse.ArgumentParser) -> None:
    """``--victim``, ``--run`` and one option per field of ``SarsaConfig`` (defaults: SA_DDPG's)."""
    from osrl_arena.victims.sarsa import SarsaConfig

    parser.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True, help="run folder (checkpoint, progress, result)")
    for f in dataclasses.fields(SarsaConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "victim":
            parser.add_argument(flag, required=True, help="a shipped victim's name (or a path to its artifact)")
        elif f.name == "hidden":
            parser.add_argument(flag, type=int, nargs=2, default=list(f.default), help=f"hidden sizes (default: {f.default})")
        else:
            parser.add_argument(flag, type=_TYPES[str(f.type)], default=None, help=f"(default: {f.default}, or the victim card's sarsa settings)")
    parser.add_argument("--ship", action="store_true", help="when done, ship the critic beside the victim and name it on its card")
    parser.add_argument("--overwrite", action="store_true", help="with --ship: replace the victim's robust-Sarsa critic")


def run_sarsa(args: argparse.Namespace) -> int:
    """``train-sarsa``: train (or resume) a robust-Sarsa critic of a victim; ``--ship`` attaches it."""
    from osrl_arena.victims import load_victim
    from osrl_arena.victims.sarsa import SarsaConfig, ship_sarsa, train_sarsa

    victim = load_victim(args.victim)
    known = ((victim.card or {}).get("sarsa") or {}).get("settings") or {}
    carded = {"action_eps_start": known.get("start"), "action_eps_end": known.get("end"), "reg": known.get("reg"),
              "action_eps_steps": known.get("steps"), "action_eps_start_step": known.get("start_step")}
    values: dict[str, Any] = {"victim": args.victim}
    for f in dataclasses.fields(SarsaConfig):
        if f.name == "victim":
            continue
        given = getattr(args, f.name)
        if given is None and carded.get(f.name) is not None:
            given = type(f.default)(carded[f.name])
        if given is not None:
            values[f.name] = tuple(given) if f.name == "hidden" else given
    card = train_sarsa(SarsaConfig(**values), Path(args.run_dir), victim=victim)
    print(f"trained {card.with_name('sarsa.model')} ({json.loads(card.read_text())['settings']})")
    if args.ship:
        print(f"shipped it beside {victim.name}: {ship_sarsa(Path(args.run_dir), victim, overwrite=args.overwrite)}")
    return 0
