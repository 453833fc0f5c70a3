"""``osrl-arena play``: one seeded match of attacker, shield and victim, optionally recorded as a video.

::

    osrl-arena play --victim ddpg-invertedpendulum --attacker uniform --eps 0.02 --attack-rate 0.5 --max-steps 200
    osrl-arena play --task InvertedPendulum-v5 --victim ddpg-invertedpendulum --attacker fgsm-action \\
        --shield osrl-paper --eps 0.3 --attack-rate 0.5 --schedule burst --video match.mp4 --max-steps 300

prints the record on one line (wrapped here)::

    InvertedPendulum-v5 seed=0 victim=ddpg-invertedpendulum attacker=uniform shield=passthrough-v1 eps=0.02: return=200 \\
        length=200 attacked_steps=107 detections=0 terminated=False

``--video OUT.mp4`` (or ``.gif``) also writes the match (see :mod:`osrl_arena.env.video`): the task rendered
offscreen, a red border on attacked steps, a yellow one where the shield fired, and beneath it true vs
perceived vs acted-on observation features over time. The record is the same with or without ``--video``.

Victims: a shipped name (``policies/``), an SB3 zip path, or the built-ins ``random-<task>`` and
``constant-<task>``; ``--task`` defaults to the victim's. Bad names and values exit with code 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

def add_arguments(parser: argparse.ArgumentParser) -> None:
    from osrl_arena.attacks.registry import ATTACKER_NAMES
    from osrl_arena.env.threat import SCHEDULES

    parser.add_argument("--task", default=None, help="Gymnasium task id (default: the victim's)")
    parser.add_argument("--victim", required=True,
                        help="shipped victim name, SB3 zip path, or random-<task> / constant-<task>")
    parser.add_argument("--attacker", default="none", help=f"attacker name (default: none): {', '.join(ATTACKER_NAMES)}")
    parser.add_argument("--shield", default="passthrough", help="shield preset (e.g. passthrough, osrl-paper), learned:PATH.zip or mix(NAME:WEIGHT,...) (default: passthrough)")
    parser.add_argument("--eps", type=float, default=None, help="L-inf budget in --eps-unit units (default: the task's middle paper eps)")
    parser.add_argument("--eps-unit", choices=["raw", "scale"], default="raw",
                        help="raw, or scale: eps x the victim card's per-feature obs_scale (SA_DDPG's state_std; default: raw)")
    parser.add_argument("--attack-rate", type=float, default=1.0, help="rho, the fraction of attackable steps (default: 1)")
    parser.add_argument("--schedule", default="bernoulli", help=f"attack schedule: {', '.join(SCHEDULES)} (default: bernoulli)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode length limit (default: the task's)")
    parser.add_argument("--video", type=Path, default=None, metavar="OUT", help="write the match to OUT.mp4 or OUT.gif")
    parser.add_argument("--fps", type=float, default=30.0, help="video frames (steps) per second (default: 30)")
    parser.add_argument("--features", type=int, nargs="+", default=None, metavar="I",
                        help="with --video: observation indices for the strip plot (default: 3 where the attack shows most)")


def resolve(args: argparse.Namespace) -> tuple[Any, str, str]:
    """``(victim, task, victim name)`` from ``--victim`` and ``--task`` (default: the victim's task)."""
    from osrl_arena.victims.builtin import resolve_victim
    from osrl_arena.errors import ConfigError

    victim, task = resolve_victim(args.victim, args.task)
    if args.task and task != args.task:  # a built-in random-<task> names its own task
        raise ConfigError(f"victim {args.victim!r} plays {task}, but --task {args.task} was given; drop --task")
    card = getattr(victim, "card", None) or {}
    return victim, task, card.get("name") or Path(args.victim).stem


def build_opponents(args: argparse.Namespace, victim: Any, victim_name: str, spec: Any) -> tuple[Any, Any]:
    """``(attacker, shield)`` from ``--attacker`` and ``--shield``, built as a tournament builds them."""
    from osrl_arena.attacks.registry import make_opponents

    return make_opponents(args.attacker, args.shield, victim, victim_name, spec)


def format_record(record: Any, victim: str, attacker: str, shield: str, eps: Any) -> str:
    """The one line ``play`` prints for a record."""
    return (
        f"{record.task} seed={record.seed} victim={victim} attacker={attacker} shield={shield} eps={eps}: "
        f"return={record.return_:.6g} length={record.length} attacked_steps={record.attacked_steps} "
        f"detections={record.detections} terminated={record.terminated}"
    )


def run(args: argparse.Namespace) -> int:
    from osrl_arena.env.tasks import get_task
    from osrl_arena.errors import ArenaError

    if args.max_steps is not None and args.max_steps < 1:
        raise ArenaError(f"--max-steps must be >= 1, got {args.max_steps}")
    if not args.fps > 0:
        raise ArenaError(f"--fps must be > 0, got {args.fps}")
    env_kwargs = dict(eps=args.eps, attack_rate=args.attack_rate, schedule=args.schedule, max_episode_steps=args.max_steps)
    if args.video is not None:
        from osrl_arena.env import video

        video.check_video_path(args.video)
        video.prepare_offscreen_gl()  # before anything imports mujoco (loading the victim makes its task)
    victim, task, victim_name = resolve(args)
    if args.eps_unit == "scale":
        scale = (getattr(victim, "card", None) or {}).get("obs_scale")
        if scale is None:
            raise ArenaError(f"--eps-unit scale needs the victim's per-feature obs_scale, but {victim_name}'s card has none; use --eps-unit raw")
        env_kwargs.update(eps_unit="scale", obs_scale=scale)
    if args.video is not None:
        arena = video.make_render_arena(task=task, **env_kwargs)
    else:
        from osrl_arena.env.arena import ArenaEnv

        arena = ArenaEnv(task=task, **env_kwargs)
    try:
        attacker, shield = build_opponents(args, victim, victim_name, arena.spec)
        eps = arena.spec.eps
        names = dict(victim=victim_name, attacker=args.attacker, shield=getattr(shield, "name", args.shield),
                     eps=f"{eps[0]:g}" if np.all(eps == eps[0]) else ",".join(f"{e:g}" for e in eps))
        if args.eps_unit != "raw":
            names["eps"] = f"{args.eps if args.eps is not None else get_task(task).middle_eps:g} ({args.eps_unit} units)"
        if args.video is not None:
            from osrl_arena.env.video import record_match

            title = (f"{task} seed={args.seed}  {args.attacker} vs {names['shield']}  eps={names['eps']} "
                     f"rate={args.attack_rate:g} {args.schedule}  victim={victim_name}")
            record = record_match(attacker, shield, victim, args.video, seed=args.seed, env=arena, fps=args.fps,
                                  features=args.features, title=title)
        else:
            from osrl_arena.env.play import play_episode

            record = play_episode(attacker, shield, victim, seed=args.seed, env=arena)
    finally:
        arena.close()
    print(format_record(record, **names))
    if args.video is not None:
        print(f"wrote {args.video} ({record.length} frames at {args.fps:g} fps)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("play", help="play one seeded match; --video records it",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(run=run)
