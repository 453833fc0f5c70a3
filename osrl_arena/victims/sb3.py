"""Loading any stable-baselines3 policy as a victim, safely; artifact cards; shipping and evaluating.

A stable-baselines3 (SB3) ``model.zip`` is a zip archive with, among others, ``data`` (JSON; values that
are not JSON are cloudpickled and base64-encoded under ``:serialized:``) and ``policy.pth`` (the policy's
``state_dict``). SB3's own ``load`` unpickles ``data``, which runs arbitrary code: a downloaded policy
could do anything. :func:`load_victim` never unpickles. It reads the plain JSON fields of ``data`` only,
loads ``policy.pth`` with ``torch.load(..., weights_only=True)`` (tensors only), and rebuilds the network
from the artifact's card plus the parameter shapes in the state dict. It decompresses only the entries it uses,
each checked against a size cap first (``MAX_WEIGHTS_ENTRY_BYTES`` and the others below), so an unused or a
bloated entry costs no memory.

Supported: DDPG, SA-DDPG and TD3 (``TD3Policy``), SAC (``SACPolicy``), PPO and A2C (``ActorCriticPolicy``),
all with ``MlpPolicy`` on a flat ``Box`` observation and a ``Box`` action space.

The actor is deterministic and maps float32 observations ``(B, N)`` to actions ``(B, M)`` in the task's
action units, the same action SB3's ``model.predict(obs, deterministic=True)`` returns:

=========================  ==========================================================================
algo                       actor
=========================  ==========================================================================
``ddpg``, ``sa-ddpg``,     ``low + (tanh-MLP(x) + 1) / 2 * (high - low)``
``td3``, ``sa-td3``
``sac``                    ``low + (tanh(mu(latent_pi(x))) + 1) / 2 * (high - low)``
``ppo``, ``a2c``           ``clamp(action_net(policy_net(x)), low, high)`` (``tanh`` + rescale when the
                           policy was built with ``squash_output=True``)
=========================  ==========================================================================

where ``x`` is the observation, normalised as VecNormalize does when the card has ``obs_mean``/``obs_var``:
``x = clip((obs - obs_mean) / sqrt(obs_var + obs_epsilon), -clip_obs, clip_obs)``.

The card (``NAME.json`` next to ``NAME.zip``) is written by :func:`ship_victim`. Its fields:

==========================  ===============================================================================
field                       meaning
==========================  ===============================================================================
``name``                    the victim's name (the file stem)
``task``                    the Gymnasium id it was trained on
``algo``                    ``ddpg``, ``sa-ddpg``, ``td3``, ``sa-td3``, ``sac``, ``ppo`` or ``a2c``
``activation``              hidden activation (``relu``, ``tanh``, ...)
``net_arch``                hidden sizes: a list, or ``{"pi": [...], "qf": [...]}`` / ``{"pi", "vf"}``
``n_critics``               number of Q heads (off-policy algorithms)
``hyperparameters``         the training configuration (free-form dict)
``timesteps``, ``seed``     environment steps the shipped model was trained for; its training seed
``wall_time_s``             training wall time in seconds up to the shipped model
``command``                 the exact training command
``natural_return``          ``{mean, std, episodes, seeds, returns}``: deterministic returns without attack
``obs_shape``, ``action_shape``, ``action_low``, ``action_high``
``sha256``, ``zip_bytes``   of the shipped zip; a mismatch is refused unless ``trust=True``
``versions``                torch, stable_baselines3, gymnasium, mujoco, numpy, python at shipping time
``sb3_artifact_version``    the SB3 version that wrote the zip
``obs_mean``, ``obs_var``,  optional VecNormalize statistics
``clip_obs``, ``obs_epsilon``
``source``, ``notes``       where the model came from; free text
``role``                    ``victim`` (default) or ``attacker`` (:mod:`osrl_arena.attacks.training`): an
                            attacker's shapes are checked against the attacker role view, not the task
==========================  ===============================================================================
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.artifacts import load_tensors, package_versions, policies_dir, read_artifact_bytes, write_atomically
from osrl_arena.env.batch import natural_returns
from osrl_arena.errors import ArtifactError
from osrl_arena.rows import blocked

VICTIM_CARD_PACKAGES = ("torch", "stable_baselines3", "gymnasium", "mujoco", "numpy")


def card_versions() -> dict[str, str]:
    """The package versions a card records (victims here, attackers in :mod:`osrl_arena.attacks.training`)."""
    return package_versions(VICTIM_CARD_PACKAGES)


ALGOS = ("ddpg", "sa-ddpg", "td3", "sa-td3", "sac", "ppo", "a2c")
"""Algorithm names a card may carry (``sa-ddpg``/``sa-td3``: DDPG/TD3 with SA-DDPG's regulariser, same network)."""

_FAMILY: dict[str, str] = {
    "ddpg": "td3",
    "sa-ddpg": "td3",
    "td3": "td3",
    "sa-td3": "td3",
    "sac": "sac",
    "ppo": "onpolicy",
    "a2c": "onpolicy",
}
# SB3's defaults: off-policy MlpPolicies use ReLU, ActorCriticPolicy uses Tanh.
_DEFAULT_ACTIVATION = {"td3": "relu", "sac": "relu", "onpolicy": "tanh"}
_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "selu": nn.SELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "leakyrelu": nn.LeakyReLU,
    "sigmoid": nn.Sigmoid,
    "softplus": nn.Softplus,
    "identity": nn.Identity,
}
# Parameter-key prefixes each family's policy.pth may hold; anything else (a features extractor with
# parameters, say) is a network this loader does not know how to rebuild.
_KNOWN_PREFIXES = {
    "td3": ("actor.mu.", "actor_target.mu.", "critic.qf", "critic_target.qf"),
    "sac": ("actor.latent_pi.", "actor.mu.", "actor.log_std", "critic.qf", "critic_target.qf"),
    "onpolicy": ("mlp_extractor.policy_net.", "mlp_extractor.value_net.", "action_net.", "value_net.", "log_std"),
}
_KEPT_ENTRIES = ("data", "policy.pth", "pytorch_variables.pth", "_stable_baselines3_version", "system_info.txt")
# Caps on what a zip may make the loader read (declared sizes, checked before decompressing anything;
# zipfile never returns more than an entry's declared size). Entries the loader does not use are never read.
_MiB = 1 << 20
MAX_WEIGHTS_ENTRY_BYTES = 256 * _MiB  # any ``*.pth`` entry
MAX_TEXT_ENTRY_BYTES = 16 * _MiB  # ``data`` (JSON), ``_stable_baselines3_version``, ``system_info.txt``
MAX_READ_BYTES = 512 * _MiB  # all the entries read from one zip together
MAX_ZIP_FILE_BYTES = 1024 * _MiB  # the zip file itself (it is read whole, to hash it)
MAX_ZIP_ENTRIES = 10_000  # zipfile parses every entry's header up front; SB3 writes about 7
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
"""What a shipped artifact's name must match (victims here, attackers in ``ship_role``)."""
_CARD_FORMAT = "osrl_arena victim card v1"


# --------------------------------------------------------------------------------------------- locations




def shipped_victims(policies: Path | None = None) -> list[str]:
    """Names of the shipped victims (one ``NAME.json`` card each), sorted."""
    folder = policies_dir() if policies is None else Path(policies)
    if not folder.is_dir():
        return []
    names = []
    for card in sorted(folder.glob("*.json")):
        try:
            data = json.loads(card.read_text())
        except (OSError, ValueError):
            continue
        # policies/ also holds dynamics-model and attacker cards: only victim cards count here.
        if str(data.get("format", "")).startswith("osrl_arena victim card") and data.get("role", "victim") == "victim":
            names.append(card.stem)
    return names


def _resolve(source: str | os.PathLike[str]) -> tuple[Path, Path | None]:
    """``(zip path, card path or None)`` of a shipped name or a path to a zip (or to its card)."""
    text = os.fspath(source)
    path = Path(text)
    looks_like_path = path.suffix in (".zip", ".json", ".model") or os.sep in text or path.exists()
    if not looks_like_path:
        zip_path = policies_dir() / f"{text}.zip"
        if not zip_path.exists() and (policies_dir() / f"{text}.model").exists():
            zip_path = policies_dir() / f"{text}.model"  # an imported DeepRL agent (osrl_arena.victims.deeprl)
        if not zip_path.exists():
            import difflib

            names = shipped_victims()
            close = difflib.get_close_matches(text, names, n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            known = ", ".join(names) if names else "none"
            raise ArtifactError(
                f"no shipped victim named {text!r}: expected {zip_path} (shipped: {known}).{hint} "
                "Pass a path to an SB3 .zip to load another policy"
            )
        path = zip_path
    if path.suffix == ".json":
        model = path.with_suffix(".model")
        path = model if model.is_file() and not path.with_suffix(".zip").is_file() else path.with_suffix(".zip")
    if not path.is_file():
        kind = "a DeepRL state dict" if path.suffix == ".model" else "an SB3 model zip"
        raise ArtifactError(f"expected {kind} at {path}, but there is no such file")
    card = path.with_suffix(".json")
    return path, (card if card.is_file() else None)


# ------------------------------------------------------------------------------------ reading the zip


@dataclass(frozen=True)
class _Artifact:
    """What an SB3 zip holds, read without unpickling anything."""

    path: Path
    raw: bytes
    sha256: str
    data: dict[str, Any]
    state: dict[str, torch.Tensor]
    entries: dict[str, bytes]


def _torch_load_tensors(blob: bytes, what: str, path: Path) -> Any:
    return load_tensors(blob, f"{path}: {what}", "re-save the model with stable-baselines3's model.save, or copy it again")


def _entry_cap(name: str) -> int:
    return MAX_WEIGHTS_ENTRY_BYTES if name.endswith(".pth") else MAX_TEXT_ENTRY_BYTES


def _read_entries(archive: zipfile.ZipFile, names: Sequence[str], path: Path) -> dict[str, bytes]:
    """``names``' bytes, each checked against its cap (and all of them against ``MAX_READ_BYTES``) before
    anything is decompressed: :class:`ArtifactError` naming the entry, its declared size and the cap."""
    infos = [archive.getinfo(n) for n in names]
    for info in infos:
        cap = _entry_cap(info.filename)
        if info.file_size > cap:
            raise ArtifactError(
                f"{path}: entry {info.filename!r} declares {info.file_size} bytes uncompressed, over the cap of "
                f"{cap} bytes for it; the zip is not a plain SB3 model (or is a zip bomb): pass the model.zip "
                "written by model.save"
            )
    total = sum(info.file_size for info in infos)
    if total > MAX_READ_BYTES:
        raise ArtifactError(
            f"{path}: entries {list(names)} declare {total} bytes uncompressed in all, over the cap of "
            f"{MAX_READ_BYTES} bytes; the zip is not a plain SB3 model: pass the model.zip written by model.save"
        )
    return {info.filename: archive.read(info) for info in infos}


def _check_entry_count(raw: bytes, path: Path) -> None:
    """Refuse a zip whose end record declares more than ``MAX_ZIP_ENTRIES`` entries, before zipfile builds
    an object for each (a central directory of millions of tiny entries would take gigabytes)."""
    end_record = getattr(zipfile, "_EndRecData", None)  # CPython's reader of that record
    if end_record is None:
        return
    try:
        record = end_record(io.BytesIO(raw))
    except (OSError, ValueError, IndexError):
        return  # ZipFile itself reports the damage
    count = int(record[zipfile._ECD_ENTRIES_TOTAL]) if record else 0
    if count > MAX_ZIP_ENTRIES:
        raise ArtifactError(
            f"{path} declares {count} zip entries, over the cap of {MAX_ZIP_ENTRIES}; an SB3 model zip has "
            "about 7: pass the model.zip written by model.save"
        )


def _read_raw(path: Path) -> bytes:
    return read_artifact_bytes(path, "model zip", cap=MAX_ZIP_FILE_BYTES)


def read_artifact(path: Path, raw: bytes | None = None) -> _Artifact:
    """Read ``data`` and ``policy.pth`` (and the small entries of ``_KEPT_ENTRIES``) of an SB3 zip; any other
    entry is left compressed, so an unused entry, however large, costs nothing."""
    if raw is None:
        raw = _read_raw(path)
    sha = hashlib.sha256(raw).hexdigest()
    try:
        _check_entry_count(raw, path)
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            names = archive.namelist()
            missing = [n for n in ("data", "policy.pth") if n not in names]
            if missing:
                shown = names if len(names) <= 20 else [*names[:20], f"... {len(names) - 20} more"]
                raise ArtifactError(
                    f"{path} is a zip but not an SB3 model: expected entries 'data' and 'policy.pth', "
                    f"missing {missing} (it has {shown}); pass the model.zip written by model.save"
                )
            entries = _read_entries(archive, [n for n in _KEPT_ENTRIES if n in names], path)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as err:
        if isinstance(err, ArtifactError):
            raise
        raise ArtifactError(
            f"{path} ({len(raw)} bytes) is not a readable zip ({type(err).__name__}: {err}); the file is "
            "truncated or corrupt: copy or download it again"
        ) from err
    try:
        data = json.loads(entries["data"].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArtifactError(f"{path}: the 'data' entry is not JSON ({err}); the artifact is corrupt") from err
    if not isinstance(data, dict):
        raise ArtifactError(f"{path}: the 'data' entry must be a JSON object, got {type(data).__name__}")
    state = _torch_load_tensors(entries["policy.pth"], "policy.pth", path)
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ArtifactError(f"{path}: policy.pth must be a state dict of tensors, got {type(state).__name__}")
    return _Artifact(path, raw, sha, data, dict(state), entries)


def _plain_fields(data: Mapping[str, Any], key: str) -> dict[str, Any]:
    """The plain JSON attributes SB3 writes next to a cloudpickled value (never its ``:serialized:``)."""
    value = data.get(key)
    if not isinstance(value, dict):
        return {}
    return {k: v for k, v in value.items() if k not in (":serialized:", ":type:")}


def _parse_array(text: Any) -> np.ndarray | None:
    """Parse numpy's ``str()`` of a 1-D float array (``'[-1. -1.]'``); None if it was elided (``...``)."""
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        return np.array([float(t) for t in text.strip().strip("[]").split()], dtype=np.float64)
    except ValueError:
        return None


@dataclass(frozen=True)
class _Spaces:
    obs_shape: tuple[int, ...]
    act_shape: tuple[int, ...]
    act_low: np.ndarray | None
    act_high: np.ndarray | None


def artifact_spaces(art: _Artifact) -> _Spaces:
    """Observation and action shapes (and bounds) recorded in an SB3 zip's ``data``."""
    shapes = []
    for key in ("observation_space", "action_space"):
        value = art.data.get(key)
        kind = str(value.get(":type:", "")) if isinstance(value, dict) else ""
        fields = _plain_fields(art.data, key)
        if "Box" not in kind or "_shape" not in fields:
            raise ArtifactError(
                f"{art.path}: expected a Box {key}, got {kind or 'none'}; only MlpPolicy on continuous "
                "(Box) observations and actions can be a victim"
            )
        shapes.append(tuple(int(s) for s in fields["_shape"]))
    act = _plain_fields(art.data, "action_space")
    low, high = _parse_array(act.get("low")), _parse_array(act.get("high"))
    if low is not None and high is not None and (low.shape != shapes[1] or high.shape != shapes[1]):
        low = high = None
    if len(shapes[0]) != 1 or len(shapes[1]) != 1:
        raise ArtifactError(
            f"{art.path}: expected flat observations and actions, got shapes {shapes[0]} and {shapes[1]}"
        )
    return _Spaces(shapes[0], shapes[1], low, high)


# ------------------------------------------------------------------------------- rebuilding the network


def _activation_name(value: Any) -> str:
    """``'relu'`` from ``'relu'``, ``'ReLU'`` or SB3's ``"<class 'torch.nn.modules.activation.ReLU'>"``."""
    text = str(value).strip().strip("<>'\" ")
    name = text.split(".")[-1].rstrip("'>").replace("_", "").lower()
    if name not in _ACTIVATIONS:
        raise ArtifactError(
            f"unsupported activation {value!r}: expected one of {', '.join(_ACTIVATIONS)}"
        )
    return name


def _family_of_state(state: Mapping[str, torch.Tensor]) -> str | None:
    if "action_net.weight" in state:
        return "onpolicy"
    if "actor.mu.weight" in state or any(k.startswith("actor.latent_pi.") for k in state):
        return "sac"
    if "actor.mu.0.weight" in state:
        return "td3"
    return None


def _linear_chain(
    state: Mapping[str, torch.Tensor], prefix: str, path: Path
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The ``(weight, bias)`` of the Linear layers of SB3's ``create_mlp`` under ``prefix``, in order.

    ``create_mlp`` alternates Linear and activation, so the Linear layers sit at indices 0, 2, 4, ...
    """
    indices = sorted(
        int(k[len(prefix) :].split(".")[0])
        for k in state
        if k.startswith(prefix) and k.endswith(".weight") and k[len(prefix) :].split(".")[0].isdigit()
    )
    if indices != list(range(0, 2 * len(indices), 2)):
        raise ArtifactError(
            f"{path}: expected Linear layers {prefix}0, {prefix}2, ... (SB3's create_mlp), got indices "
            f"{indices}; only MlpPolicy networks can be rebuilt"
        )
    layers = []
    for i in indices:
        w, b = state[f"{prefix}{i}.weight"], state.get(f"{prefix}{i}.bias")
        if w.ndim != 2 or b is None or b.shape != (w.shape[0],):
            raise ArtifactError(f"{path}: layer {prefix}{i} is not a Linear layer with bias ({tuple(w.shape)})")
        if layers and layers[-1][0].shape[0] != w.shape[1]:
            raise ArtifactError(
                f"{path}: layer {prefix}{i} expects {w.shape[1]} inputs but the layer before has "
                f"{layers[-1][0].shape[0]} outputs; the state dict is inconsistent"
            )
        layers.append((w, b))
    return layers


def _linear(weight: torch.Tensor, bias: torch.Tensor) -> nn.Linear:
    layer = nn.Linear(weight.shape[1], weight.shape[0])
    with torch.no_grad():
        layer.weight.copy_(weight.float())
        layer.bias.copy_(bias.float())
    return layer


def _sequential(
    layers: Sequence[tuple[torch.Tensor, torch.Tensor]],
    activation: str,
    *,
    after_last: bool,
    final: nn.Module | None = None,
) -> nn.Sequential:
    modules: list[nn.Module] = []
    for i, (w, b) in enumerate(layers):
        modules.append(_linear(w, b))
        if i < len(layers) - 1 or after_last:
            modules.append(_ACTIVATIONS[activation]())
    if final is not None:
        modules.append(final)
    return nn.Sequential(*modules)


def _single_linear(state: Mapping[str, torch.Tensor], prefix: str, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        return state[f"{prefix}weight"], state[f"{prefix}bias"]
    except KeyError as err:
        raise ArtifactError(f"{path}: expected parameter {err.args[0]} in policy.pth; it is missing") from err


class ObsNormalizer(nn.Module):
    """VecNormalize's observation transform, ``clip((x - mean) / sqrt(var + epsilon), -clip, clip)``.

    Identity when built without statistics. Differentiable (zero gradient where the clip is active).
    """

    def __init__(
        self,
        mean: np.ndarray | None = None,
        var: np.ndarray | None = None,
        clip: float = 10.0,
        epsilon: float = 1e-8,
    ) -> None:
        super().__init__()
        self.active = mean is not None
        n = 0 if mean is None else len(mean)
        self.register_buffer("mean", torch.as_tensor(np.zeros(n) if mean is None else mean, dtype=torch.float32))
        std = np.zeros(n) if var is None else np.sqrt(np.asarray(var, dtype=np.float64) + epsilon)
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.active:
            return obs
        return torch.clamp((obs - self.mean) / self.std, -self.clip, self.clip)


class SB3Actor(nn.Module):
    """Deterministic actor: observations ``(B, N)`` -> actions ``(B, M)`` in task units (module docstring)."""

    def __init__(
        self,
        normalizer: ObsNormalizer,
        net: nn.Sequential,
        act_low: np.ndarray,
        act_high: np.ndarray,
        output: Literal["squash", "clip"],
    ) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = net
        self.output = output
        self.register_buffer("act_low", torch.as_tensor(act_low, dtype=torch.float32))
        self.register_buffer("act_high", torch.as_tensor(act_high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(self.normalizer(obs))
        if self.output == "squash":
            # The net ends in tanh; SB3's unscale_action, term for term (same float32 rounding).
            return self.act_low + (0.5 * (out + 1.0) * (self.act_high - self.act_low))
        # As SB3's predict clips Gaussian means to the action space (np.clip), but differentiably.
        return torch.clamp(out, self.act_low, self.act_high)


class SB3Critic(nn.Module):
    """First Q head: ``(obs (B, N), act (B, M) in task units) -> Q (B, 1)``.

    SB3's off-policy critics take actions rescaled to [-1, 1] (``scale_action``); this module does that.
    """

    def __init__(self, normalizer: ObsNormalizer, q: nn.Sequential, act_low: np.ndarray, act_high: np.ndarray) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.q = q
        self.register_buffer("act_low", torch.as_tensor(act_low, dtype=torch.float32))
        self.register_buffer("act_high", torch.as_tensor(act_high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        scaled = 2.0 * ((act - self.act_low) / (self.act_high - self.act_low)) - 1.0
        return self.q(torch.cat([self.normalizer(obs), scaled], dim=-1))


class SB3Value(nn.Module):
    """State value of PPO/A2C: ``obs (B, N) -> V (B, 1)``."""

    def __init__(self, normalizer: ObsNormalizer, net: nn.Sequential) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.normalizer(obs))


def _arch(net_arch: Any, second: str) -> dict[str, list[int]]:
    """Normalise a card's ``net_arch`` (list, or dict with ``pi`` and ``qf``/``vf``) to a dict."""
    if isinstance(net_arch, list):
        return {"pi": [int(x) for x in net_arch], second: [int(x) for x in net_arch]}
    if isinstance(net_arch, dict) and "pi" in net_arch and second in net_arch:
        return {"pi": [int(x) for x in net_arch["pi"]], second: [int(x) for x in net_arch[second]]}
    raise ArtifactError(
        f"card net_arch must be a list of hidden sizes or a dict with 'pi' and {second!r}, got {net_arch!r}"
    )


def compact_arch(arch: dict[str, list[int]]) -> list[int] | dict[str, list[int]]:
    """``net_arch`` as a card writes it: one list when actor and critic share it."""
    values = list(arch.values())
    return values[0] if values[0] == values[1] else arch


@dataclass
class _Built:
    algo: str
    activation: str
    net_arch: dict[str, list[int]]
    n_critics: int
    actor: SB3Actor
    critic: SB3Critic | None
    value: SB3Value | None
    spaces: _Spaces


def build_policy(art: _Artifact, card: Mapping[str, Any], algo: str | None, act_bounds: tuple[np.ndarray, np.ndarray] | None) -> _Built:
    """Rebuild actor, critic/value of ``art`` from the card (may be empty), an explicit algo and the shapes."""
    path, state, data = art.path, art.state, art.data
    spaces = artifact_spaces(art)
    found = _family_of_state(state)
    if found is None:
        raise ArtifactError(
            f"{path}: policy.pth holds no DDPG/TD3 (actor.mu.0), SAC (actor.mu) or PPO/A2C (action_net) "
            f"network (keys: {', '.join(list(state)[:6])}, ...); only those SB3 MlpPolicies are supported"
        )
    for source, given in (("card", card.get("algo")), ("algo argument", algo)):
        if given is None:
            continue
        if given not in ALGOS:
            raise ArtifactError(f"{source} says algo {given!r}: expected one of {', '.join(ALGOS)}")
        if _FAMILY[given] != found:
            names = [a for a in ALGOS if _FAMILY[a] == found]
            raise ArtifactError(
                f"{path}: {source} says algo {given!r}, but policy.pth holds a {'/'.join(names)} network; "
                f"fix the {source}"
            )
    if algo is not None and card.get("algo") is not None and algo != card["algo"]:
        raise ArtifactError(f"{path}: algo argument {algo!r} contradicts the card's {card['algo']!r}")
    policy_kwargs = _plain_fields(data, "policy_kwargs")
    if card.get("algo"):
        name = str(card["algo"])
    elif algo is not None:
        name = algo
    elif found == "onpolicy":
        name = "ppo" if "clip_range" in data else "a2c"  # only PPO saves a clip_range
    elif found == "td3":
        name = "td3" if sum(k.endswith(".0.weight") and k.startswith("critic.qf") for k in state) > 1 else "ddpg"
    else:
        name = "sac"
    stored_act = policy_kwargs.get("activation_fn")
    if stored_act is None and "policy_kwargs" in data:
        # SB3 saves policy_kwargs as given: no activation_fn there means the policy class's default.
        stored_act = _DEFAULT_ACTIVATION[found]
    activation = _activation_name(card.get("activation") or stored_act or _DEFAULT_ACTIVATION[found])
    if card.get("activation") and stored_act and _activation_name(stored_act) != activation:
        raise ArtifactError(
            f"{path}: the card says activation {card['activation']!r} but the zip was built with "
            f"{stored_act}; fix the card"
        )
    unknown = [k for k in state if not k.startswith(_KNOWN_PREFIXES[found])]
    if unknown:
        raise ArtifactError(
            f"{path}: policy.pth has parameters this loader cannot place ({', '.join(unknown[:5])}); "
            "only MlpPolicy with the default features extractor is supported"
        )
    n_obs, n_act = spaces.obs_shape[0], spaces.act_shape[0]
    if act_bounds is not None:
        low, high = act_bounds
    elif card.get("action_low") is not None and card.get("action_high") is not None:
        low, high = np.asarray(card["action_low"], float), np.asarray(card["action_high"], float)
    elif spaces.act_low is not None and spaces.act_high is not None:
        low, high = spaces.act_low, spaces.act_high
    else:
        raise ArtifactError(
            f"{path}: the action bounds cannot be read from the zip; load it with task=... to take them "
            "from the task"
        )
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ArtifactError(f"{path}: expected finite action bounds, got low={low} high={high}")
    if card.get("obs_mean") is not None:
        normalizer = ObsNormalizer(
            np.asarray(card["obs_mean"], float),
            np.asarray(card["obs_var"], float),
            float(card.get("clip_obs", 10.0)),
            float(card.get("obs_epsilon", 1e-8)),
        )
        if normalizer.mean.shape != (n_obs,) or normalizer.std.shape != (n_obs,):
            raise ArtifactError(
                f"{path}: card obs_mean/obs_var must have shape ({n_obs},), got "
                f"{tuple(normalizer.mean.shape)} and {tuple(normalizer.std.shape)}"
            )
    else:
        normalizer = ObsNormalizer()

    critic: SB3Critic | None = None
    value: SB3Value | None = None
    n_critics = 0
    if found in ("td3", "sac"):
        if found == "td3":
            pi = _linear_chain(state, "actor.mu.", path)
            pi_hidden = [int(w.shape[0]) for w, _ in pi[:-1]]
            actor_net = _sequential(pi, activation, after_last=False, final=nn.Tanh())
            first_in, out = pi[0][0].shape[1], pi[-1][0].shape[0]
        else:
            latent = _linear_chain(state, "actor.latent_pi.", path)
            mu = _single_linear(state, "actor.mu.", path)
            pi_hidden = [int(w.shape[0]) for w, _ in latent]
            actor_net = _sequential(latent + [mu], activation, after_last=False, final=nn.Tanh())
            first_in, out = (latent[0][0] if latent else mu[0]).shape[1], mu[0].shape[0]
        q = _linear_chain(state, "critic.qf0.", path)
        if not q:
            raise ArtifactError(f"{path}: expected a critic (critic.qf0.*) in policy.pth; it is missing")
        n_critics = len({k.split(".")[1] for k in state if k.startswith("critic.qf")})
        arch = {"pi": pi_hidden, "qf": [int(w.shape[0]) for w, _ in q[:-1]]}
        if q[0][0].shape[1] != n_obs + n_act or q[-1][0].shape[0] != 1:
            raise ArtifactError(
                f"{path}: expected a critic from {n_obs}+{n_act} inputs to 1 output, got "
                f"{q[0][0].shape[1]} -> {q[-1][0].shape[0]}"
            )
        critic = SB3Critic(normalizer, _sequential(q, activation, after_last=False), low, high)
        output: Literal["squash", "clip"] = "squash"
        second = "qf"
    else:
        latent = _linear_chain(state, "mlp_extractor.policy_net.", path)
        mean = _single_linear(state, "action_net.", path)
        squash = bool(policy_kwargs.get("squash_output", False))
        actor_net = _sequential(latent + [mean], activation, after_last=False, final=nn.Tanh() if squash else None)
        first_in, out = (latent[0][0] if latent else mean[0]).shape[1], mean[0].shape[0]
        vf = _linear_chain(state, "mlp_extractor.value_net.", path)
        v = _single_linear(state, "value_net.", path)
        value = SB3Value(normalizer, _sequential(vf + [v], activation, after_last=False))
        arch = {"pi": [int(w.shape[0]) for w, _ in latent], "vf": [int(w.shape[0]) for w, _ in vf]}
        output = "squash" if squash else "clip"
        second = "vf"
    if (first_in, out) != (n_obs, n_act):
        raise ArtifactError(
            f"{path}: the actor maps {first_in} inputs to {out} outputs but the zip's spaces say "
            f"observations ({n_obs},) and actions ({n_act},); the artifact is inconsistent"
        )
    if card.get("net_arch") is not None and _arch(card["net_arch"], second) != arch:
        raise ArtifactError(
            f"{path}: the card says net_arch {card['net_arch']} but policy.pth holds {compact_arch(arch)}; "
            "fix the card or re-ship the victim"
        )
    actor = SB3Actor(normalizer, actor_net, low, high, output)
    for module in (actor, critic, value):
        if module is not None:
            module.eval().requires_grad_(False)
    return _Built(name, activation, arch, n_critics, actor, critic, value, spaces)


@lru_cache(maxsize=32)
def _task_spaces(task: str) -> tuple[tuple[int, ...], tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    import gymnasium as gym

    try:
        env = gym.make(task)
    except Exception as err:  # gymnasium raises its own error types for unknown ids / missing deps
        raise ArtifactError(f"cannot make task {task!r}: {type(err).__name__}: {err}") from err
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(act_space, gym.spaces.Box) or not isinstance(obs_space, gym.spaces.Box):
            raise ArtifactError(f"task {task!r}: expected Box observations and actions, got {obs_space} / {act_space}")
        return (
            tuple(obs_space.shape),
            tuple(act_space.shape),
            tuple(float(x) for x in act_space.low),
            tuple(float(x) for x in act_space.high),
        )
    finally:
        env.close()


def _check_task(path: Path, spaces: _Spaces, task: str, card_task: Any) -> tuple[np.ndarray, np.ndarray]:
    """The task's action bounds, after checking the policy's shapes (and stored bounds) fit the task."""
    obs_shape, act_shape, low, high = _task_spaces(task)
    trained = f" (its card says it was trained on {card_task})" if card_task and card_task != task else ""
    if spaces.obs_shape != obs_shape or spaces.act_shape != act_shape:
        raise ArtifactError(
            f"{path}: the policy takes observations of shape {spaces.obs_shape} and gives actions of shape "
            f"{spaces.act_shape}, but task {task} has observations {obs_shape} and actions {act_shape}"
            f"{trained}; load it for the task it was trained on"
        )
    low_a, high_a = np.asarray(low), np.asarray(high)
    if spaces.act_low is not None and spaces.act_high is not None and not (
        np.allclose(spaces.act_low, low_a, rtol=1e-5) and np.allclose(spaces.act_high, high_a, rtol=1e-5)
    ):
        raise ArtifactError(
            f"{path}: the policy was trained with action bounds [{spaces.act_low}, {spaces.act_high}] but task "
            f"{task} has [{low_a}, {high_a}]{trained}; load it for the task it was trained on"
        )
    return low_a, high_a


# ------------------------------------------------------------------------------------------- the victim


class SB3Victim(BaseAgent):
    """A stable-baselines3 policy as the arena's victim, rebuilt without unpickling.

    Attributes:
        actor: ``torch.nn.Module``, float32 observations ``(B, N)`` -> actions ``(B, M)`` in task units;
            deterministic and differentiable w.r.t. the observation. Parameters do not require grad.
        critic: ``(obs (B, N), act (B, M)) -> Q (B, 1)`` (first Q head) for DDPG/TD3/SAC, else None.
        value: ``obs (B, N) -> V (B, 1)`` for PPO/A2C, else None.
        card: the artifact card (``{}`` when loaded from a zip without one).
        sha256: hex sha256 of the zip's bytes.
        name, algo, task: the victim's name (card name or file stem), algorithm, task (None if unknown).
        obs_dim, act_dim: N and M.
        act_low, act_high: the action bounds used for rescaling/clipping, shape (M,).
        path: the zip it came from.
    """

    role = "victim"

    def __init__(
        self,
        actor: SB3Actor,
        critic: SB3Critic | None,
        value: SB3Value | None,
        *,
        card: dict[str, Any],
        sha256: str,
        name: str,
        algo: str,
        task: str | None,
        path: Path,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.critic = critic
        self.value = value
        self.card = card
        self.sha256 = sha256
        self.name = name
        self.algo = algo
        self.task = task
        self.path = path
        self.act_low = actor.act_low.double().numpy()
        self.act_high = actor.act_high.double().numpy()
        self.act_dim = int(self.act_low.shape[0])
        first = next(m for m in actor.net if isinstance(m, nn.Linear))
        self.obs_dim = int(first.in_features)

    def __repr__(self) -> str:
        return f"SB3Victim(name={self.name!r}, algo={self.algo!r}, task={self.task!r}, sha256={self.sha256[:12]}...)"

    def setup(self, spec: ArenaSpec) -> None:
        """Check the arena's task fits the policy, then store the spec."""
        if (spec.obs_dim, spec.act_dim) != (self.obs_dim, self.act_dim) or (self.task and spec.task != self.task):
            from osrl_arena.env.tasks import TASKS

            same_physics = bool(self.task) and self.task in TASKS and spec.task in TASKS and (
                TASKS[self.task].base_task == TASKS[spec.task].base_task
            )
            fix = (
                f"it runs in task {self.task} ({TASKS[self.task].layout or 'the plain layout'}): play that task"
                if same_physics else f"pick a victim trained on {spec.task}"
            )
            raise ArtifactError(
                f"victim {self.name} ({self.task or 'unknown task'}) takes observations ({self.obs_dim},) and "
                f"gives actions ({self.act_dim},), but the arena plays {spec.task} with observations "
                f"({spec.obs_dim},) and actions ({spec.act_dim},); {fix}"
            )
        super().setup(spec)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions: ``(n, N)`` -> ``(n, M)`` float64 (a single ``(N,)`` gives ``(M,)``)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
            raise ValueError(
                f"victim {self.name} expects observations of shape (n, {self.obs_dim}), got {np.shape(obs)}"
            )
        with torch.no_grad():
            out = blocked(self.actor, torch.from_numpy(np.ascontiguousarray(x.reshape(-1, self.obs_dim))))
        actions = out.numpy().astype(np.float64)
        return actions[0] if x.ndim == 1 else actions


def _read_card(path: Path) -> dict[str, Any]:
    try:
        card = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArtifactError(f"the card {path} is not readable JSON ({err}); re-ship the victim") from err
    if not isinstance(card, dict):
        raise ArtifactError(f"the card {path} must be a JSON object, got {type(card).__name__}")
    return card


def _victim(
    art: _Artifact, card: dict[str, Any], task: str | None, algo: str | None, name: str
) -> tuple[SB3Victim, _Built]:
    task = task or card.get("task")
    # An attacker's card (``role: attacker``) names the task it attacks, but its policy maps the attacker
    # role view's (history * (N + 3),) to (N,), not the task's (N,) to (M,): LearnedAttacker.setup checks
    # those shapes against the arena instead.
    as_victim = card.get("role", "victim") == "victim"
    bounds = _check_task(art.path, artifact_spaces(art), task, card.get("task")) if task and as_victim else None
    built = build_policy(art, card, algo, bounds)
    return SB3Victim(
        built.actor,
        built.critic,
        built.value,
        card=card,
        sha256=art.sha256,
        name=name,
        algo=built.algo,
        task=task,
        path=art.path,
    ), built


def _checked_artifact(source: str | os.PathLike[str], trust: bool, algo: str | None) -> tuple[_Artifact, dict[str, Any]]:
    """The artifact and card of ``source``, its sha256 checked against the card unless ``trust``."""
    path, card_path = _resolve(source)
    if algo is not None and algo not in ALGOS:
        raise ArtifactError(f"algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    card = _read_card(card_path) if card_path is not None else {}
    raw = _read_raw(path)
    sha = hashlib.sha256(raw).hexdigest()
    if card_path is None and not trust and algo is None:
        raise ArtifactError(
            f"{path} has no card ({path.with_suffix('.json').name}), so nothing vouches for it; pass the "
            "algorithm it was trained with (algo=..., --algo) or trust=True (--trust) to infer it"
        )
    if card_path is not None and not trust:
        expected = card.get("sha256")
        if not expected:
            raise ArtifactError(f"the card {card_path} has no sha256; re-ship the victim or pass trust=True")
        if sha != expected:
            raise ArtifactError(
                f"{path} has sha256 {sha[:16]}..., but its card says {str(expected)[:16]}...: the file was "
                "modified, truncated or replaced; re-ship it, or pass trust=True (--trust) if you trust it"
            )
    return read_artifact(path, raw), card


def load_victim(
    source: str | os.PathLike[str],
    task: str | None = None,
    trust: bool = False,
    *,
    algo: str | None = None,
) -> SB3Victim:
    """Load a stable-baselines3 policy as a victim without unpickling anything.

    Args:
        source: a shipped victim's name (``policies/NAME.zip`` + ``NAME.json``), or a path to an SB3 zip
            of DDPG, SA-DDPG, TD3, SAC, PPO or A2C; a card ``STEM.json`` next to it is used if present.
        task: the task it will play; default the card's. Shapes (and action bounds) must match it.
        trust: accept a zip whose sha256 differs from its card's, or that has no card (the algorithm is
            then inferred from the network's parameter names).
        algo: for a zip without a card: the algorithm it was trained with (then ``trust`` is not needed).

    Raises:
        ArtifactError: missing, truncated, corrupt or tampered artifacts; shapes that do not fit ``task``.
    """
    path, card_path = _resolve(source)
    if path.suffix == ".model":  # SA_DDPG's released agents (plain state dicts)
        from osrl_arena.victims.deeprl import load_deeprl_victim

        return load_deeprl_victim(path, _read_card(card_path) if card_path is not None else {}, task, trust)
    art, card = _checked_artifact(source, trust, algo)
    return _victim(art, card, task, algo, str(card.get("name") or art.path.stem))[0]


def policy_state(source: str | os.PathLike[str], task: str, trust: bool = False) -> dict[str, torch.Tensor]:
    """The SB3 policy's state dict (``policy.pth``) of a victim, checked as :func:`load_victim` checks it.

    For starting a training run from a shipped victim's weights (``train-victim --init-from NAME``): the
    sha256 must match the card unless ``trust``, the shapes must fit ``task``, and nothing is unpickled.
    """
    path, card_path = _resolve(source)
    if card_path is None and not trust:
        raise ArtifactError(
            f"{path} has no card ({path.with_suffix('.json').name}) to pin the weights a run starts from; "
            "ship it first (osrl-arena ship-victim) and pass the shipped name"
        )
    art, card = _checked_artifact(path, trust, None)
    _check_task(art.path, artifact_spaces(art), task, card.get("task"))
    return dict(art.state)


# ------------------------------------------------------------------------------ evaluating and shipping


def evaluate_victim(
    name_or_path: str | os.PathLike[str],
    episodes: int = 50,
    seed: int = 0,
    trust: bool = False,
    *,
    task: str | None = None,
) -> np.ndarray:
    """Natural returns of a victim over ``episodes`` episodes seeded ``seed, seed + 1, ...``.

    With the card's defaults (50 episodes from seed 0) this reproduces the card's ``natural_return``.

    Returns:
        float64 array of shape ``(episodes,)``.
    """
    victim = load_victim(name_or_path, task=task, trust=trust)
    if victim.task is None:
        raise ArtifactError(f"{victim.path} has no card naming its task; pass task=... (--task)")
    return natural_returns(victim, victim.task, episodes, seed)


def slim_zip(art: _Artifact) -> bytes:
    """The SB3 zip without optimiser state, byte-for-byte reproducible.

    SB3's ``load`` insists on every state dict it saved (``set_parameters(exact_match=True)``), so the
    optimisers stay but with their per-parameter state (Adam moments: twice the network) emptied; an
    optimizer loads such a state dict and starts its moments afresh.
    """
    # The optimisers' ``*.pth`` entries besides those read_artifact read; any other entry is dropped unread.
    try:
        with zipfile.ZipFile(io.BytesIO(art.raw)) as source:
            extra = [n for n in source.namelist() if n.endswith(".pth") and n not in art.entries]
            entries = {**art.entries, **_read_entries(source, extra, art.path)}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as err:
        raise ArtifactError(
            f"{art.path}: cannot read its optimiser entries ({type(err).__name__}: {err}); the file is "
            "truncated or corrupt: copy or download it again"
        ) from err
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(entries):
            blob = entries[name]
            if name not in _KEPT_ENTRIES:
                opt = _torch_load_tensors(blob, name, art.path)
                if not (isinstance(opt, dict) and "param_groups" in opt):
                    continue
                buf = io.BytesIO()
                torch.save({"state": {}, "param_groups": opt["param_groups"]}, buf)
                blob = buf.getvalue()
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, blob)
    return out.getvalue()


_SB3_CLASSES = {"ddpg": "DDPG", "sa-ddpg": "DDPG", "td3": "TD3", "sa-td3": "TD3", "sac": "SAC", "ppo": "PPO", "a2c": "A2C"}


def sb3_reference(algo: str, activation: str, net_arch: Any, n_critics: int, state: Mapping[str, torch.Tensor], env: Any) -> Any:
    """SB3's own model of ``algo`` for ``env``, with the given architecture and the policy weights ``state``.

    The reference a shipped policy is checked against: SB3's policy class is built from plain fields and
    ``load_state_dict`` takes the tensors (strict: every key and shape must match), so nothing is unpickled,
    unlike SB3's ``load``. Raises :class:`ArtifactError` if SB3's policy for that architecture has other keys.
    """
    import stable_baselines3

    family = _FAMILY[algo]
    kwargs: dict[str, Any] = {"net_arch": net_arch, "activation_fn": _ACTIVATIONS[activation]}
    extra: dict[str, Any] = {}
    if family != "onpolicy":
        extra["buffer_size"] = 1  # the replay buffer is never used here
        if family == "td3" and n_critics:
            kwargs["n_critics"] = n_critics
    model = getattr(stable_baselines3, _SB3_CLASSES[algo])("MlpPolicy", env, policy_kwargs=kwargs, device="cpu", **extra)
    try:
        model.policy.load_state_dict(dict(state), strict=True)
    except RuntimeError as err:
        raise ArtifactError(
            f"SB3's {_SB3_CLASSES[algo]} policy with net_arch {net_arch}, {activation} does not take these weights "
            f"({' '.join(str(err).split())[:300]})"
        ) from err
    return model


def _verify_with_sb3(zip_path: Path, victim: SB3Victim, task: str, card: Mapping[str, Any], seed: int,
                     built: Any, state: Mapping[str, torch.Tensor]) -> None:
    """Check that SB3's own policy, holding the zip's weights (:func:`sb3_reference`), predicts what ``victim``
    does: the card's algo, activation and observation statistics describe the model. Nothing is unpickled."""
    import gymnasium as gym

    env = gym.make(task)
    model = sb3_reference(victim.algo, built.activation, compact_arch(built.net_arch), built.n_critics, state, env)
    rng = np.random.default_rng(seed)
    obs_rows = []
    obs, _ = env.reset(seed=seed)
    for _ in range(64):
        obs_rows.append(np.asarray(obs, dtype=np.float64))
        # Half policy, half uniform actions: states on and just off the policy's own path.
        action = rng.uniform(victim.act_low, victim.act_high) if rng.random() < 0.5 else victim.act(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
    env.close()
    batch = np.stack(obs_rows)
    sb3_in = batch
    if card.get("obs_mean") is not None:
        var = np.asarray(card["obs_var"]) + float(card.get("obs_epsilon", 1e-8))
        clip = float(card.get("clip_obs", 10.0))
        sb3_in = np.clip((batch - np.asarray(card["obs_mean"])) / np.sqrt(var), -clip, clip)
    expected, _ = model.predict(sb3_in, deterministic=True)
    got = victim.act(batch)
    scale = float(np.max(victim.act_high - victim.act_low))
    diff = float(np.max(np.abs(got - expected)))
    if diff > 1e-5 * scale:
        raise ArtifactError(
            f"{zip_path}: the rebuilt actor differs from SB3's predict by up to {diff:.3g}; the card's "
            "algo/activation/obs statistics do not describe this model"
        )


def ship_victim(
    model_zip: str | os.PathLike[str],
    name: str,
    task: str,
    algo: str,
    command: str,
    hyperparameters: Mapping[str, Any],
    timesteps: int,
    seed: int,
    wall_time_s: float,
    notes: str = "",
    episodes: int = 50,
    *,
    policies: str | os.PathLike[str] | None = None,
    obs_norm: Mapping[str, Any] | None = None,
    source: str = "",
    overwrite: bool = False,
    verify_with_sb3: bool = True,
) -> Path:
    """Ship a trained SB3 model as victim ``name``: slimmed ``NAME.zip`` plus its card ``NAME.json``.

    The zip keeps SB3's format (``data``, ``policy.pth``, ``pytorch_variables.pth``, version and system
    info; optimisers with their state emptied), so both SB3's ``load`` and :func:`load_victim` read it.
    The natural return is measured with the rebuilt victim over seeds ``0 .. episodes-1``, exactly as
    :func:`evaluate_victim` does, so that re-evaluating reproduces the card.

    Args:
        model_zip: the SB3 zip to ship (read as plain JSON and tensors: never unpickled).
        name: the victim's name, ``[A-Za-z0-9][A-Za-z0-9._-]*``, e.g. ``ddpg-hopper-s0``.
        task, algo: the Gymnasium id it was trained on; one of :data:`ALGOS`.
        command: the exact training command.
        hyperparameters: the training configuration (JSON-serialisable).
        timesteps, seed, wall_time_s: steps, seed and wall time of the training up to this model.
        notes: free text for the card.
        episodes: evaluation episodes for the card's natural return.
        policies: destination folder (default :func:`policies_dir`).
        obs_norm: VecNormalize statistics ``{"obs_mean", "obs_var", "clip_obs", "obs_epsilon"}``, if the
            policy was trained on normalised observations.
        source: where the model came from (recorded on the card).
        overwrite: replace an existing victim of the same name.
        verify_with_sb3: check that SB3's own policy class, holding these weights, predicts what the rebuilt
            actor does (:func:`sb3_reference`).

    Returns:
        the path of the card, ``POLICIES/NAME.json``.
    """
    if not NAME_RE.match(name):
        raise ValueError(f"name must match {NAME_RE.pattern} (e.g. ddpg-hopper-s0), got {name!r}")
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    folder = policies_dir() if policies is None else Path(policies)
    zip_out, card_out = folder / f"{name}.zip", folder / f"{name}.json"
    if not overwrite and (zip_out.exists() or card_out.exists()):
        raise ArtifactError(f"victim {name} is already shipped in {folder}; pick another name or pass overwrite")
    original = read_artifact(Path(model_zip))
    slim = slim_zip(original)
    art = read_artifact(zip_out, slim)
    card: dict[str, Any] = {"format": _CARD_FORMAT, "name": name, "task": task, "algo": algo}
    if obs_norm is not None:
        card["obs_mean"] = [float(x) for x in obs_norm["obs_mean"]]
        card["obs_var"] = [float(x) for x in obs_norm["obs_var"]]
        card["clip_obs"] = float(obs_norm.get("clip_obs", 10.0))
        card["obs_epsilon"] = float(obs_norm.get("obs_epsilon", 1e-8))
    victim, built = _victim(art, card, task, None, name)
    spaces = built.spaces
    folder.mkdir(parents=True, exist_ok=True)
    if verify_with_sb3:
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            tmp_zip = Path(tmp) / f"{name}.zip"
            tmp_zip.write_bytes(slim)
            _verify_with_sb3(tmp_zip, victim, task, card, seed, built, art.state)
    returns = natural_returns(victim, task, episodes, 0)
    card.update(
        {
            "activation": built.activation,
            "net_arch": compact_arch(built.net_arch),
            **({"n_critics": built.n_critics} if built.n_critics else {}),
            "hyperparameters": dict(hyperparameters),
            "timesteps": int(timesteps),
            "seed": int(seed),
            "wall_time_s": float(wall_time_s),
            "command": command,
            "natural_return": natural_return_entry(returns),
            "obs_shape": list(spaces.obs_shape),
            "action_shape": list(spaces.act_shape),
            "action_low": [float(x) for x in victim.act_low],
            "action_high": [float(x) for x in victim.act_high],
            "sha256": art.sha256,
            "zip_bytes": len(slim),
            "versions": card_versions(),
            "sb3_artifact_version": original.entries.get("_stable_baselines3_version", b"?").decode(errors="replace"),
            "source": source or str(model_zip),
            "notes": notes,
        }
    )
    text = json.dumps(card, indent=1, allow_nan=False) + "\n"
    write_atomically(((zip_out, slim), (card_out, text.encode())))
    return card_out


def natural_return_entry(returns: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """A card's ``natural_return``: mean, std and every return of episodes seeded ``seed, seed + 1, ...``."""
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "episodes": int(len(returns)),
        "seeds": list(range(seed, seed + len(returns))),
        "returns": [float(r) for r in returns],
    }


def card_matches(card: Mapping[str, Any], returns: np.ndarray, seed: int = 0, rel_tol: float = 1e-6,
                 abs_tol: float = 1e-6) -> bool | None:
    """Whether ``returns`` (from ``seed``) reproduce the card's natural return within ``rel_tol`` (``abs_tol``
    near zero); None if not comparable.

    Not exact equality: the card was measured on another machine, and another BLAS, CPU or thread count
    changes the last bits of a return (45.59162223872508 vs ...09) without changing the policy. A relative
    1e-6 absorbs that and still catches a different model, task or seeds.
    """
    nat = card.get("natural_return")
    if not isinstance(nat, dict) or "mean" not in nat:
        return None
    seeds = nat.get("seeds") or [0]
    if int(nat.get("episodes", -1)) != len(returns) or int(seeds[0]) != seed:
        return None
    return math.isclose(float(np.mean(returns)), float(nat["mean"]), rel_tol=rel_tol, abs_tol=abs_tol)


__all__ = [
    "ALGOS",
    "NAME_RE",
    "ObsNormalizer",
    "SB3Actor",
    "SB3Critic",
    "SB3Value",
    "SB3Victim",
    "artifact_spaces",
    "build_policy",
    "card_matches",
    "card_versions",
    "compact_arch",
    "evaluate_victim",
    "load_victim",
    "natural_returns",
    "policies_dir",
    "read_artifact",
    "ship_victim",
    "shipped_victims",
    "slim_zip",
]
