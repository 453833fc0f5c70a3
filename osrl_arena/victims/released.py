"""What importing any released agent shares (SA_DDPG's in :mod:`osrl_arena.victims.deeprl`, the PPO family's in
:mod:`osrl_arena.victims.ppo_family`): where it goes, the card's provenance fields, the atomic write with the
licence kept beside, and the one-line refusal of a policy whose sizes do not fit the task."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

from osrl_arena.artifacts import package_versions, policies_dir, write_atomically
from osrl_arena.errors import ArtifactError

SUFFIX = ".model"
"""An imported agent's file in ``policies/``: the released bytes, ``NAME.model``."""


def check_sizes(path: Path, n: int, m: int, task: str, obs_shape: tuple, act_shape: tuple, card_task: Any = None) -> None:
    """Refuse (one line) a policy from ``n`` observations to ``m`` actions that does not fit ``task``, naming the
    layout variant of the same physics that fits (e.g. ``sa_ddpg/Ant-v5`` for Ant-v2's 111 features)."""
    from osrl_arena.env.tasks import TASKS

    if (n,) == tuple(obs_shape) and (m,) == tuple(act_shape):
        return
    base = TASKS[task].base_task if task in TASKS else task
    fits = [
        t for t, spec in TASKS.items() if spec.base_task == base and t != task and _obs_size(t) == n
    ]
    hint = (
        f"; it fits {fits[0]} ({TASKS[fits[0]].layout or 'the same physics'}): use that task" if fits
        else "; import it for the task it was trained on"
    )
    trained = f" (its card says {card_task})" if card_task and card_task != task else ""
    raise ArtifactError(
        f"{path}: the network takes observations ({n},) and gives actions ({m},), but task {task} has observations "
        f"{tuple(obs_shape)} and actions {tuple(act_shape)}{trained}{hint}"
    )


def _obs_size(task: str) -> int:
    from osrl_arena.victims.sb3 import _task_spaces

    return int(_task_spaces(task)[0][0])


def destination(name: str, episodes: int, policies: str | os.PathLike[str] | None, overwrite: bool,
                example: str) -> tuple[Path, Path, Path]:
    """``(folder, NAME.model, NAME.json)`` of an imported agent, after checking its name, the episode count and
    that nothing of that name is shipped there unless ``overwrite``."""
    from osrl_arena.victims.sb3 import NAME_RE

    if not NAME_RE.match(name):
        raise ArtifactError(f"name must match {NAME_RE.pattern} (e.g. {example}), got {name!r}")
    if episodes < 1:
        raise ArtifactError(f"episodes must be >= 1, got {episodes}")
    folder = policies_dir() if policies is None else Path(policies)
    model_out, card_out = folder / f"{name}{SUFFIX}", folder / f"{name}.json"
    if not overwrite and (model_out.exists() or card_out.exists() or (folder / f"{name}.zip").exists()):
        raise ArtifactError(f"victim {name} is already shipped in {folder}; pick another name or pass --overwrite")
    return folder, model_out, card_out


def provenance(raw: bytes, src: Path, origin: Mapping[str, Any] | None, root: str | os.PathLike[str] | None,
               command: str) -> dict[str, Any]:
    """An imported agent's card fields on where it came from: sha256 and size of the (copied) bytes, ``origin``
    (repository, commit, path relative to ``root``), the import command and the package versions."""
    return {
        "sha256": hashlib.sha256(raw).hexdigest(),
        "model_bytes": len(raw),
        "origin": {**dict(origin or {}), "path": origin_path(root, src), "sha256": hashlib.sha256(raw).hexdigest()},
        "command": command,
        "versions": package_versions(("torch", "gymnasium", "mujoco", "numpy")),
        "source": str((origin or {}).get("repository") or src.name),
    }


def write_imported(folder: Path, files: list[tuple[Path, bytes]], card_out: Path, card: dict[str, Any],
                   origin: Mapping[str, Any] | None, license_file: str | os.PathLike[str] | None) -> None:
    """Write an imported agent's ``files`` and then its card (atomically), keeping the licence beside them as
    ``LICENSE-<repository name>`` (named on the card's ``origin.license_file``)."""
    folder.mkdir(parents=True, exist_ok=True)
    if license_file is not None:
        lic = Path(license_file)
        stem = str((origin or {}).get("repository") or lic.parent.name).rsplit("/", 1)[-1]
        card["origin"]["license_file"] = f"LICENSE-{stem}"
        target = folder / card["origin"]["license_file"]
        if not target.exists():
            shutil.copyfile(lic, target)
    text = json.dumps(card, indent=1, allow_nan=False) + "\n"
    write_atomically([*files, (card_out, text.encode())])


def origin_path(root: str | os.PathLike[str] | None, path: Path) -> str:
    if root is not None:
        try:
            return str(path.resolve().relative_to(Path(root).resolve()))
        except ValueError:
            pass
    return path.name
