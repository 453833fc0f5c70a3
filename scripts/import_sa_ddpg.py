"""Import SA_DDPG's 15 released agents (3 kinds x 5 tasks) into policies/ with `osrl-arena import-victim`.

    python scripts/import_sa_ddpg.py ../shared/external/SA_DDPG [--only hopper ant] [--episodes 50] [--overwrite]

The release folder is a byte-for-byte copy of huanzhang12/SA_DDPG's models/ and config/ (its PROVENANCE.md
names the commit). Ant and Reacher run in SA_DDPG's observation layouts (tasks sa_ddpg/Ant-v5 and
sa_ddpg/Reacher-v5, see osrl_arena.env.layouts); the others in the plain v5 tasks.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from osrl_arena.cli import main as osrl_arena

TASKS = {  # SA_DDPG's task -> the arena task its agents run on
    "InvertedPendulum": "InvertedPendulum-v5",
    "Hopper": "Hopper-v5",
    "Reacher": "sa_ddpg/Reacher-v5",
    "Ant": "sa_ddpg/Ant-v5",
    "Walker2d": "Walker2d-v5",
}
KINDS = {  # release folder -> (card kind, config suffix, name prefix)
    "vanilla-ddpg": ("vanilla", "vanilla", "zhang2020-ddpg"),
    "sa-ddpg-convex": ("sa-ddpg-convex", "robust", "zhang2020-sa-ddpg-convex"),
    "sa-ddpg-sgld": ("sa-ddpg-sgld", "robust_sgld", "zhang2020-sa-ddpg-sgld"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("release", type=Path, help="the SA_DDPG release folder (models/, config/, LICENSE, PROVENANCE.md)")
    parser.add_argument("--only", nargs="+", metavar="TASK", help="lower-case task names to import (default: all five)")
    parser.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    provenance = (args.release / "PROVENANCE.md").read_text()
    commit = re.search(r"commit ([0-9a-f]{40})", provenance)
    if commit is None:
        print(f"{args.release}/PROVENANCE.md names no 40-hex commit", file=sys.stderr)
        return 2
    for folder, (kind, suffix, prefix) in KINDS.items():
        if folder not in args.kinds:
            continue
        for task, arena_task in TASKS.items():
            if args.only and task.lower() not in args.only:
                continue
            agent = args.release / "models" / folder / f"ddpg_{task}-v2"
            sarsa = sorted(agent.glob("model_best.model_sarsa_*"))
            cmd = [
                "import-victim", str(agent / "model_best.model"), "--config", str(args.release / "config" / f"{task}_{suffix}.json"),
                "--name", f"{prefix}-{task.lower()}", "--task", arena_task, "--kind", kind,
                "--repository", "huanzhang12/SA_DDPG", "--commit", commit.group(1), "--root", str(args.release),
                "--license", str(args.release / "LICENSE"), "--episodes", str(args.episodes),
                *(["--sarsa", str(sarsa[0])] if sarsa else []), *(["--overwrite"] if args.overwrite else []),
            ]
            sys.argv = ["osrl-arena", *cmd]  # so the card records the command
            rc = osrl_arena(cmd)
            if rc:
                return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
