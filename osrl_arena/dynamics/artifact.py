"""Dynamics model artifacts: a tensor-only weights file plus a JSON card.

    policies/dyn-<victim>-<kind>.pt     torch.save of {name: tensor} (the state dict), nothing else
    policies/dyn-<victim>-<kind>.json   the card: kind, sizes, normalisation, sha256 of the .pt, data, scores

Weights are read with ``torch.load(weights_only=True)`` (no pickled code runs) from the very bytes whose
sha256 was checked against the card, so a tampered or truncated file is refused before it is parsed.
The folder is ``policies/`` at the repository root, or ``$OSRL_ARENA_POLICIES``.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path
from typing import Any

import torch

from osrl_arena.dynamics.models import KINDS, DynamicsModel, build_model
from osrl_arena.errors import ArtifactError
from osrl_arena.artifacts import load_tensors, one_line, policies_dir, read_artifact_bytes

CARD_FORMAT = "osrl-arena/dynamics-card-v1"




def artifact_stem(victim: str, kind: str, directory: str | Path | None = None) -> Path:
    """``<dir>/dyn-<victim>-<kind>`` (add ``.pt`` / ``.json``)."""
    if kind not in KINDS:
        raise ValueError(f"unknown dynamics kind {kind!r}: expected one of {', '.join(KINDS)}")
    return Path(directory if directory is not None else policies_dir()) / f"dyn-{victim}-{kind}"


def _json_safe(value: Any) -> Any:
    """NaN / inf floats become null, so the card is strict JSON (readable by jq, browsers, ...)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _write_card(path: Path, card: dict[str, Any]) -> None:
    path.write_text(json.dumps(_json_safe(card), indent=2, allow_nan=False) + "\n")


def _stem(path: str | Path) -> Path:
    path = Path(path)
    return path.with_suffix("") if path.suffix in (".pt", ".json") else path


def save_dynamics(model: DynamicsModel, path: str | Path, card: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write ``<path>.pt`` and ``<path>.json``; ``card`` adds fields (task, data, scores, command...).

    Returns the two paths. The card's ``sha256`` is of the .pt file's bytes.
    """
    stem = _stem(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    buf = io.BytesIO()
    torch.save(tensors, buf)
    blob = buf.getvalue()
    pt, js = stem.with_suffix(".pt"), stem.with_suffix(".json")
    full = {
        "format": CARD_FORMAT,
        **(card or {}),
        "model": model.config(),
        "normalisation": {k: tensors[k].tolist() for k in ("obs_mean", "obs_std", "act_mean", "act_std", "delta_mean", "delta_std")},
        "init_obs_mean": tensors["init_obs_mean"].tolist(),
        "init_obs_std": tensors["init_obs_std"].tolist(),
        "residual_std": tensors["residual_std"].tolist(),
        "weights_file": pt.name,
        "sha256": hashlib.sha256(blob).hexdigest(),
    }
    pt.write_bytes(blob)
    _write_card(js, full)
    return pt, js


def read_card(path: str | Path) -> dict[str, Any]:
    """The card of an artifact (``path`` with or without ``.pt`` / ``.json``)."""
    js = _stem(path).with_suffix(".json")
    if not js.exists():
        raise ArtifactError(
            f"dynamics card {js} not found; train the model with "
            f"`osrl-arena train-dynamics --victim VICTIM --kind KIND` (or set OSRL_ARENA_POLICIES)"
        )
    try:
        card = json.loads(js.read_text())
    except json.JSONDecodeError as err:
        raise ArtifactError(f"dynamics card {js} is not valid JSON ({err}); re-run train-dynamics to rewrite it") from err
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        got = card.get("format") if isinstance(card, dict) else type(card).__name__
        raise ArtifactError(f"{js}: expected a card of format {CARD_FORMAT!r}, got {got!r}")
    return card


def update_card(path: str | Path, **fields: Any) -> dict[str, Any]:
    """Add or replace card fields (scores computed after saving); the weights and their hash are untouched."""
    card = read_card(path)
    card.update(fields)
    _write_card(_stem(path).with_suffix(".json"), card)
    return card


def load_dynamics(path: str | Path) -> tuple[DynamicsModel, dict[str, Any]]:
    """Load a model and its card, refusing files whose sha256 differs from the card's. Eval mode."""
    card = read_card(path)
    stem = _stem(path)
    pt = stem.parent / str(card.get("weights_file", stem.with_suffix(".pt").name))
    if not pt.exists():
        raise ArtifactError(f"dynamics weights {pt} not found (named by card {stem.with_suffix('.json')}); re-run train-dynamics")
    blob = read_artifact_bytes(pt, "dynamics model")
    digest = hashlib.sha256(blob).hexdigest()
    if digest != card.get("sha256"):
        raise ArtifactError(
            f"{pt}: sha256 {digest[:12]}... does not match the card's {str(card.get('sha256'))[:12]}...; the file "
            "was modified or truncated. Re-run train-dynamics to make it again, or restore it from git"
        )
    tensors = load_tensors(
        blob, str(pt), "re-save it with torch.save(model.state_dict()) (tensors only), or re-run train-dynamics"
    )
    if not isinstance(tensors, dict) or not all(isinstance(v, torch.Tensor) for v in tensors.values()):
        raise ArtifactError(f"{pt}: expected a dict of tensors, got {type(tensors).__name__}")
    try:
        model = build_model(card["model"])
        model.load_state_dict(tensors, strict=True)
    except (KeyError, ValueError, RuntimeError) as err:
        raise ArtifactError(f"{pt}: weights do not fit the card's model {card.get('model')}: {one_line(str(err))}") from err
    model.sha256 = digest  # what a shield built on it records of it (attacker cards, tournament rows)
    return model.eval(), card
