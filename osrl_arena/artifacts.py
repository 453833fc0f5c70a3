"""What every shipped artifact shares: where they live, the package versions a card records, and an
atomic write of an artifact with its card."""

from __future__ import annotations

import hashlib
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

#: Packages whose versions a card or a result row records.
RECORDED_PACKAGES = ("osrl_arena", "torch", "stable_baselines3", "gymnasium", "pettingzoo", "mujoco", "numpy")


def policies_dir() -> Path:
    """The folder of shipped artifacts: ``$OSRL_ARENA_POLICIES`` if set, else ``policies/`` of the repo."""
    env = os.environ.get("OSRL_ARENA_POLICIES")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "policies"


def package_versions(packages: Iterable[str] = RECORDED_PACKAGES) -> dict[str, str]:
    """Python's and ``packages``' versions ("not installed" for a missing one)."""
    out = {"python": platform.python_version()}
    for dist in packages:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def version_differences(carded: Any) -> list[str]:
    """How the installed Python and packages differ from a card's ``versions``, one
    ``"NAME CARD (card) vs INSTALLED (installed)"`` each; empty when they agree or the card records none."""
    if not isinstance(carded, dict) or not carded:
        return []
    installed = package_versions([k for k in carded if k != "python"])
    return [f"{k} {carded[k]} (card) vs {installed.get(k)} (installed)" for k in carded
            if str(carded[k]) != installed.get(k)]


#: The largest artifact file read (whole, to hash it): shipped weights are a few MB.
MAX_ARTIFACT_BYTES = 1 << 30


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_artifact_bytes(path: Path, what: str = "artifact", cap: int | None = None) -> bytes:
    """The bytes of ``path``, or :class:`~osrl_arena.errors.ArtifactError` in one line if it cannot be read or
    is over ``cap`` (default ``MAX_ARTIFACT_BYTES``; checked before reading)."""
    from osrl_arena.errors import ArtifactError

    try:
        size = path.stat().st_size
        cap = MAX_ARTIFACT_BYTES if cap is None else cap
        if size > cap:
            raise ArtifactError(
                f"{path} is {size} bytes, over the cap of {cap} bytes for a {what}; shipped ones "
                "are a few MB: pass the file osrl_arena wrote"
            )
        return path.read_bytes()
    except OSError as err:
        raise ArtifactError(f"cannot read {path}: {' '.join(str(err).split())}") from err


def refused_global(message: str) -> str:
    """``io.open`` from torch's "Unsupported global: GLOBAL io.open was not ..." or "Trying to load unsupported
    GLOBAL posix.system whose module posix is blocked" (or "" if it names none)."""
    import re

    found = re.search(r"unsupported global(?:: GLOBAL)? ([\w.]+)", message, re.IGNORECASE)
    return found.group(1) if found else ""


def one_line(text: str) -> str:
    """``text`` without ANSI escapes, its whitespace runs (newlines, tabs) folded into single spaces."""
    import re

    return " ".join(re.sub(r"\x1b\[[0-9;]*m", "", text).split())


def load_tensors(blob: bytes, what: str, remedy: str) -> Any:
    """``torch.load`` of ``blob`` with ``weights_only=True`` (tensors and plain containers only: never runs pickled
    code), or :class:`~osrl_arena.errors.ArtifactError` in one line naming ``what`` and ending in ``remedy``.

    torch's own refusal is several lines inviting ``weights_only=False``; it is replaced by one line naming
    the refused global.
    """
    import io
    import pickle

    import torch

    from osrl_arena.errors import ArtifactError

    try:
        return torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # weights_only=True refuses any object but tensors and plain containers: loading it would run code.
        name = refused_global(str(err))
        detail = f" (it needs {name})" if name else ""
        raise ArtifactError(
            f"{what} holds pickled Python objects{detail}, not plain tensors; osrl_arena never unpickles "
            f"artifacts: {remedy}"
        ) from err
    except Exception as err:  # torch raises RuntimeError, EOFError, ... on malformed input
        text = one_line(str(err))
        if "Weights only load failed" in text or "Unsupported global" in text:  # an older torch's RuntimeError
            name = refused_global(text)
            detail = f" (it needs {name})" if name else ""
            raise ArtifactError(
                f"{what} holds pickled Python objects{detail}, not plain tensors; osrl_arena never unpickles "
                f"artifacts: {remedy}"
            ) from err
        first = text[:200] if text else "no detail"
        raise ArtifactError(
            f"{what} ({len(blob)} bytes) is not a readable torch file ({type(err).__name__}: {first}); it is "
            f"truncated or corrupt: {remedy}"
        ) from err


def write_atomically(files: Iterable[tuple[Path, bytes]]) -> None:
    """Write each (path, bytes) under a temporary name, then rename: a crash never leaves half a file, nor
    (written in order, the card last) an artifact whose card is missing."""
    for path, blob in files:
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
