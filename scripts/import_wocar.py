"""Import WocaR-PPO's five released agents into policies/ with `osrl-arena import-victim`.

    python scripts/import_wocar.py ../shared/external/WocaR-RL [--only hopper ant] [--episodes 50] [--overwrite]

The release folder is a byte-for-byte copy of umd-huang-lab/WocaR-RL's WocaR-PPO/src/ models/ and config/ (its
PROVENANCE.md names the commit). Ant runs in the v2 observation layout (task sa_ddpg/Ant-v5: 111 features, the
84 contact forces zero); the others in the plain v5 tasks. The format is recognised by content (no --kind).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from osrl_arena.cli import main as osrl_arena

AGENTS = {  # victim name -> (released file, its training config, arena task)
    "liang2022-wocar-ppo-hopper": ("wocar_hopper.model", "config_hopper_robust_q_ppo_sgld.json", "Hopper-v5"),
    "liang2022-wocar-ppo-walker2d": ("wocar_walker.model", "config_walker_robust_q_ppo_sgld.json", "Walker2d-v5"),
    "liang2022-wocar-ppo-halfcheetah": ("wocar_halfcheetah.model", "config_halfcheetah_robust_q_ppo_sgld.json", "HalfCheetah-v5"),
    "liang2022-wocar-ppo-mlp-halfcheetah": ("halfcheetah.model", "config_halfcheetah_robust_q_ppo_sgld.json", "HalfCheetah-v5"),
    "liang2022-wocar-ppo-ant": ("wocar_ant.model", "config_ant_robust_q_ppo.json", "sa_ddpg/Ant-v5"),
}
#: The README's "Pretrained Models" table (pretrained agent / paper's median), per task: PROVENANCE.md of the release.
PUBLISHED = {
    "Hopper-v5": "Hopper-v2 3624 / 3616 (no attack), 3056 / 3277 (heuristic), 2642 / 2579 (evasion)",
    "Walker2d-v5": "Walker2d-v2 4132 / 4156 (no attack), 4157 / 4093 (heuristic), 2932 / 2722 (evasion)",
    "HalfCheetah-v5": "HalfCheetah-v2 6336 / 6032 (no attack), 5319 / 5226 (heuristic), 4432 / 4269 (evasion)",
    "sa_ddpg/Ant-v5": "Ant-v2 5465 / 5596 (no attack), 4624 / 5831 (heuristic), 3342 / 3164 (evasion)",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("release", type=Path, help="the WocaR-RL release folder (models/, config/, LICENSE, PROVENANCE.md)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="suffixes of the victims to import (hopper, mlp-halfcheetah, ...)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    commit = re.search(r"commit\s+([0-9a-f]{40})", (args.release / "PROVENANCE.md").read_text())
    if commit is None:
        print(f"{args.release}/PROVENANCE.md names no 40-hex commit", file=sys.stderr)
        return 2
    for name, (model, config, task) in AGENTS.items():
        if args.only and name.removeprefix("liang2022-wocar-ppo-") not in args.only:
            continue
        cmd = [
            "import-victim", str(args.release / "models" / model), "--config", str(args.release / "config" / config),
            "--name", name, "--task", task, "--repository", "umd-huang-lab/WocaR-RL", "--commit", commit.group(1),
            "--root", str(args.release), "--license", str(args.release / "LICENSE"), "--episodes", str(args.episodes),
            "--notes", f"released in WocaR-PPO/src/ of the repository; the README's pretrained-agent / paper-median "
            f"returns: {PUBLISHED[task]} (one README row per task: it does not say which of the two HalfCheetah files)",
            *(["--overwrite"] if args.overwrite else []),
        ]
        sys.argv = ["osrl-arena", *cmd]  # so the card records the command
        rc = osrl_arena(cmd)
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
