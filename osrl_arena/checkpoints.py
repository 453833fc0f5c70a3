"""Training checkpoints that resume without unpickling: tensors, ``.npz`` arrays and JSON only.

SB3's own ``save``/``load`` (and ``save_replay_buffer``) pickle: loading a crafted checkpoint runs its payload.
A checkpoint here is, in ``RUN/checkpoint/``:

    state-STEPS.pt     ``torch.save`` of plain tensors, containers and numbers: SB3's ``get_parameters()`` (the
                       policy and every optimiser's state dict), its extra torch variables (SAC's
                       ``log_ent_coef``), the step, update and episode counters and the replay buffer's size;
                       read back with ``torch.load(weights_only=True)`` (:func:`osrl_arena.artifacts.load_tensors`)
    replay-STEPS.npz   the filled part of an off-policy replay buffer, ``pos`` and ``full`` (``np.savez``; read
                       back with ``np.load(allow_pickle=False)``)
    meta.json          written last, naming the format and STEPS: the checkpoint is the files it names

Each file goes to a temporary name and is renamed; ``meta.json`` is renamed last, and files of older steps are
removed only after it, so a kill at any moment leaves one complete checkpoint. Resuming builds a fresh model
from the run's config and loads this state into it (``set_parameters(exact_match=True)``).

A checkpoint of the older, pickle-based format (``model.zip`` resumed with SB3's ``load``, ``replay.pkl``) is
never loaded: :func:`find_checkpoint` refuses it in one line (:class:`~osrl_arena.errors.ArtifactError`).
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "osrl_arena checkpoint v2"
#: The replay buffer's arrays, as SB3's ``ReplayBuffer`` names them.
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _attr(model: Any, name: str) -> Any:
    """``model.a.b`` for ``name`` ``"a.b"`` (names from the model's own ``_get_torch_save_params``, never a file's)."""
    for part in name.split("."):
        model = getattr(model, part)
    return model


def state_path(ck: Path, steps: int) -> Path:
    return ck / f"state-{int(steps)}.pt"


def replay_path(ck: Path, steps: int) -> Path:
    return ck / f"replay-{int(steps)}.npz"


def _replace(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        write(fh)
    os.replace(tmp, path)


def find_checkpoint(ck: Path, legacy_remedy: str) -> dict[str, Any] | None:
    """``ck/meta.json`` of a complete checkpoint of this format, or None where there is none.

    Raises:
        ArtifactError: ``ck`` holds a checkpoint of the older pickle-based format (``model.zip`` with a
            ``meta.json`` of no format, or ``replay.pkl``): it is not resumed, since loading it would unpickle
            it; the message ends in ``legacy_remedy``.
    """
    from osrl_arena.errors import ArtifactError

    meta: Any = None
    try:
        meta = json.loads((ck / "meta.json").read_text())
    except (OSError, ValueError):
        meta = None
    if isinstance(meta, dict) and meta.get("format") == FORMAT:
        if not state_path(ck, int(meta["timesteps"])).is_file():
            raise ArtifactError(f"{ck}/meta.json names {state_path(ck, int(meta['timesteps'])).name}, which is "
                                f"missing; {legacy_remedy}")
        return meta
    if any(ck.glob("state-*.pt")):
        return None  # the first checkpoint of this format, killed before its meta.json: nothing to resume
    old = [name for name in ("model.zip", "replay.pkl") if (ck / name).exists()]
    if old:
        raise ArtifactError(
            f"{ck} holds an old pickle-based checkpoint ({', '.join(old)}), which is never resumed (loading it "
            f"would unpickle it); {legacy_remedy}"
        )
    return None


def save_tensor_file(path: Path, obj: Any) -> None:
    """``torch.save`` of ``obj`` (plain tensors, containers and numbers) to ``path``, atomically."""
    import torch

    _replace(path, lambda fh: torch.save(obj, fh))


def load_tensor_file(path: Path, remedy: str) -> Any:
    """What :func:`save_tensor_file` wrote to ``path``, read with ``torch.load(weights_only=True)``."""
    from osrl_arena.artifacts import load_tensors

    return load_tensors(path.read_bytes(), str(path), remedy)


def save_state(model: Any, path: Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``model``'s parameters, optimisers, torch variables and counters to ``path`` (tensors only)."""
    _, variables = model._get_torch_save_params()
    state: dict[str, Any] = {
        "format": FORMAT,
        "params": model.get_parameters(),
        "variables": {name: _attr(model, name).detach().clone() for name in variables},
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "episode_num": int(getattr(model, "_episode_num", 0)),
        "buffer_size": int(getattr(model, "buffer_size", 0) or 0),
        "extra": dict(extra or {}),
    }
    save_tensor_file(path, state)


def load_state(path: Path, remedy: str) -> dict[str, Any]:
    """The state :func:`save_state` wrote to ``path``, read with ``torch.load(weights_only=True)``."""
    from osrl_arena.errors import ArtifactError

    state = load_tensor_file(path, remedy)
    if not isinstance(state, dict) or state.get("format") != FORMAT or not isinstance(state.get("params"), dict):
        raise ArtifactError(f"{path} is not an {FORMAT} state file; {remedy}")
    return state


def restore_state(model: Any, state: dict[str, Any], what: str, remedy: str) -> None:
    """Load ``state`` (from :func:`load_state`) into a fresh ``model`` built with the run's config."""
    import torch

    from osrl_arena.errors import ArtifactError

    names, variables = model._get_torch_save_params()
    params, saved_vars = state["params"], state.get("variables") or {}
    if set(params) != set(names) or set(saved_vars) != set(variables):
        raise ArtifactError(f"{what} holds the state of {sorted(params)} + {sorted(saved_vars)}, this model needs "
                            f"{sorted(names)} + {sorted(variables)}; {remedy}")
    try:
        model.set_parameters(params, exact_match=True, device="cpu")
        with torch.no_grad():
            for name in variables:
                _attr(model, name).copy_(saved_vars[name])
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ArtifactError(f"{what} does not fit this run's model ({first}); {remedy}") from err
    model.num_timesteps = int(state["num_timesteps"])
    model._n_updates = int(state["n_updates"])
    model._episode_num = int(state["episode_num"])


def save_replay(buffer: Any, path: Path) -> None:
    """Write the filled part of an SB3 ``ReplayBuffer`` with ``pos`` and ``full`` to ``path`` (``.npz``)."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {name: getattr(buffer, name)[:n] for name in REPLAY_ARRAYS if getattr(buffer, name, None) is not None}
    arrays["pos"] = np.asarray(buffer.pos, dtype=np.int64)
    arrays["full"] = np.asarray(buffer.full, dtype=bool)
    arrays["buffer_size"] = np.asarray(buffer.buffer_size, dtype=np.int64)
    _replace(path, lambda fh: np.savez(fh, **arrays))


def load_replay(buffer: Any, path: Path, remedy: str) -> None:
    """Fill an empty SB3 ``ReplayBuffer`` of the same size from ``path`` (``np.load(allow_pickle=False)``)."""
    from osrl_arena.errors import ArtifactError

    try:
        with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except (OSError, ValueError, EOFError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ArtifactError(f"{path} is not a readable replay buffer (.npz of arrays, no pickles: {first}); "
                            f"{remedy}") from err
    try:
        size, pos, full = int(data["buffer_size"]), int(data["pos"]), bool(data["full"])
    except (KeyError, TypeError, ValueError) as err:
        raise ArtifactError(f"{path} lacks the replay buffer's size, pos or full; {remedy}") from err
    n = size if full else pos
    if size != buffer.buffer_size or not 0 <= pos < size:
        raise ArtifactError(f"{path} holds a replay buffer of {size} (pos {pos}), this run's has "
                            f"{buffer.buffer_size}; {remedy}")
    for name in REPLAY_ARRAYS:
        target = getattr(buffer, name, None)
        if target is None:
            continue
        got = data.get(name)
        if got is None or got.shape != (n, *target.shape[1:]) or got.dtype != target.dtype:
            shape = None if got is None else (got.shape, str(got.dtype))
            raise ArtifactError(f"{path}: replay array {name} is {shape}, expected {((n, *target.shape[1:]), str(target.dtype))}; "
                                f"{remedy}")
        target[:n] = got
    buffer.pos, buffer.full = pos, full


def remove_other_steps(ck: Path, steps: int) -> None:
    """Remove the state and replay files of steps other than ``steps`` (after ``meta.json`` names ``steps``)."""
    keep = {state_path(ck, steps).name, replay_path(ck, steps).name}
    for pattern in ("state-*.pt", "replay-*.npz"):
        for path in ck.glob(pattern):
            if path.name not in keep:
                path.unlink(missing_ok=True)
