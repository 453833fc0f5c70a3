"""SA_DDPG's released agents (DeepRL state dicts) as victims: importing, loading, robust-Sarsa critics.

SA_DDPG (Zhang et al., NeurIPS 2020; built on Shangtong Zhang's DeepRL) saves an agent as a plain torch
state dict, ``model_best.model``, with

======================  ====================================================================================
keys                    network
======================  ====================================================================================
``fc_action.{0,2,4}``   actor: Linear(N, 400), ReLU, Linear(400, 300), ReLU, Linear(300, M), then tanh; its
                        output in [-1, 1] is the env action (clipped to the action space), on the raw
                        observation (SA_DDPG's state normaliser is the identity for DDPG)
``fc_critic.{0,2,4}``   critic: Linear(N + M, 400), ReLU, Linear(400, 300), ReLU, Linear(300, 1) on
                        ``concat(observation, action)``
======================  ====================================================================================

and, for its robust-Sarsa (RS) attack, ``model_best.model_sarsa_<start>_<end>_<steps>_<start_step>_<reg>``: the
same layout, where ``fc_action`` is the agent's actor and ``fc_critic`` a robust Q of the agent's policy.

Loading never unpickles: ``torch.load(..., weights_only=True)`` reads tensors and plain containers only, and
the keys and shapes must be exactly the ones above. :func:`import_victim` copies a released file byte for byte
into ``policies/NAME.model`` (so the card's sha256 is the original file's), writes the card with where it
came from, SA_DDPG's fixed per-feature ``state_std`` (the arena's ``eps_unit="scale"``: eps means
``eps * state_std`` per feature, as in SA_DDPG) and the clean return over seeded episodes. The victim is an
:class:`~osrl_arena.victims.sb3.SB3Victim` (same ``actor``/``critic`` interface), so every gradient attack
works on it.

Card fields beyond :mod:`osrl_arena.victims.sb3`'s: ``artifact`` (``deeprl``), ``kind`` (``vanilla``,
``sa-ddpg-convex``, ``sa-ddpg-sgld``), ``obs_scale`` (and ``obs_scale_source``), ``state_mean``,
``action_mean``, ``action_std``, ``layout``, ``attack`` (SA_DDPG's attack settings for the task: eps,
iterations, ``sarsa_action_ratio``), ``sarsa`` (file, sha256, training settings) and ``origin``
(repository, commit, path and sha256 of the original file, licence).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from osrl_arena.artifacts import load_tensors, read_artifact_bytes
from osrl_arena.errors import ArtifactError
from osrl_arena.victims.ppo_family import is_ppo_family, victim_from_bytes
from osrl_arena.victims.released import check_sizes, destination, origin_path, provenance, write_imported

KINDS = {"vanilla": "ddpg", "sa-ddpg-convex": "sa-ddpg", "sa-ddpg-sgld": "sa-ddpg"}
"""Released kinds and the algorithm each is (SA-DDPG with the convex-relaxation or the SGLD regulariser)."""

SARSA_SUFFIX = ".sarsa.model"
_LAYERS = (0, 2, 4)
_CARD_FORMAT = "osrl_arena victim card v1"
_SARSA_NAME = re.compile(r"model_sarsa_(?P<start>[^_]+)_(?P<end>[^_]+)_(?P<steps>[^_]+)_(?P<start_step>[^_]+)_(?P<reg>[^_]+)$")


# ------------------------------------------------------------------------------------------- reading


def read_state_dict(raw: bytes, path: Path, what: str = "agent", critic_only: bool = False) -> dict[str, torch.Tensor]:
    """The DeepRL state dict in ``raw``, checked to be exactly an SA_DDPG actor + critic (module docstring), or
    with ``critic_only`` either that or a critic alone (``fc_critic.{0,2,4}``: a critic trained by train-sarsa)."""
    state = load_tensors(raw, str(path), "expected SA_DDPG's plain state dict: copy it again")
    expected = {f"{net}.{i}.{p}" for net in ("fc_action", "fc_critic") for i in _LAYERS for p in ("weight", "bias")}
    alone = {k for k in expected if k.startswith("fc_critic")}
    if critic_only and isinstance(state, Mapping) and set(state) == alone:
        expected = alone
    if not isinstance(state, Mapping) or set(state) != expected:
        got = sorted(state)[:8] if isinstance(state, Mapping) else type(state).__name__
        raise ArtifactError(
            f"{path}: expected an SA_DDPG {what} state dict with keys fc_action.{{0,2,4}} and fc_critic.{{0,2,4}} "
            f"(weight, bias), got {got}"
        )
    if not all(isinstance(v, torch.Tensor) and v.is_floating_point() for v in state.values()):
        raise ArtifactError(f"{path}: every entry of the state dict must be a float tensor")
    out = {k: v.detach().to(torch.float32) for k, v in state.items()}
    for net in sorted({k.split(".")[0] for k in out}):
        w = [out[f"{net}.{i}.weight"] for i in _LAYERS]
        b = [out[f"{net}.{i}.bias"] for i in _LAYERS]
        chain = all(x.ndim == 2 for x in w) and all(y.ndim == 1 and y.shape[0] == x.shape[0] for x, y in zip(w, b))
        chain = chain and w[1].shape[1] == w[0].shape[0] and w[2].shape[1] == w[1].shape[0]
        if not chain:
            raise ArtifactError(f"{path}: the {net} layers do not chain ({[tuple(x.shape) for x in w]})")
        if not all(torch.isfinite(t).all() for t in (*w, *b)):
            raise ArtifactError(f"{path}: {net} has non-finite weights; the file is corrupt")
    if "fc_action.0.weight" not in out:
        if out["fc_critic.4.weight"].shape[0] != 1:
            raise ArtifactError(f"{path}: the critic must end in one output, got {out['fc_critic.4.weight'].shape[0]}")
        return out
    n, m = out["fc_action.0.weight"].shape[1], out["fc_action.4.weight"].shape[0]
    if out["fc_critic.0.weight"].shape[1] != n + m or out["fc_critic.4.weight"].shape[0] != 1:
        raise ArtifactError(
            f"{path}: the critic takes {out['fc_critic.0.weight'].shape[1]} inputs, expected obs + action = {n + m}"
        )
    return out


def _mlp(state: Mapping[str, torch.Tensor], net: str, squash: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k, i in enumerate(_LAYERS):
        w, b = state[f"{net}.{i}.weight"], state[f"{net}.{i}.bias"]
        lin = nn.Linear(w.shape[1], w.shape[0])
        with torch.no_grad():
            lin.weight.copy_(w)
            lin.bias.copy_(b)
        layers.append(lin)
        if k < len(_LAYERS) - 1:
            layers.append(nn.ReLU())
    if squash:
        layers.append(nn.Tanh())
    seq = nn.Sequential(*layers)
    for p in seq.parameters():
        p.requires_grad_(False)
    return seq.eval()


class DeepRLCritic(nn.Module):
    """``(obs (B, N), act (B, M)) -> Q (B, 1)``: SA_DDPG's critic on ``concat(obs, act)``, actions in env units."""

    def __init__(self, q: nn.Sequential) -> None:
        super().__init__()
        self.q = q

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.q(torch.cat([obs, act], dim=-1))


def build_networks(state: Mapping[str, torch.Tensor], act_low: np.ndarray, act_high: np.ndarray) -> tuple[nn.Module, nn.Module]:
    """``(actor, critic)``: the actor is ``clip(tanh(MLP(x)), low, high)``, an :class:`SB3Actor` in ``clip`` mode."""
    from osrl_arena.victims.sb3 import ObsNormalizer, SB3Actor

    actor = SB3Actor(ObsNormalizer(), _mlp(state, "fc_action", squash=True), act_low, act_high, "clip").eval()
    return actor, DeepRLCritic(_mlp(state, "fc_critic", squash=False)).eval()


def _sha256(raw: bytes) -> str:
    return hashlib.sha256(raw).hexdigest()


def _read(path: Path) -> bytes:
    return read_artifact_bytes(path, "DeepRL state dict")


def load_deeprl_victim(path: Path, card: dict[str, Any], task: str | None, trust: bool) -> Any:
    """The victim in ``path`` (a ``.model``) with its card, sha256 checked unless ``trust``; shapes fit ``task``."""
    from osrl_arena.victims.sb3 import SB3Victim, _task_spaces

    raw = _read(path)
    sha = _sha256(raw)
    if not card and not trust:
        raise ArtifactError(
            f"{path} has no card ({path.with_suffix('.json').name}), so nothing vouches for it or names its task; "
            "import it with `osrl-arena import-victim` (or pass trust=True and task=...)"
        )
    if card and not trust and sha != card.get("sha256"):
        raise ArtifactError(
            f"{path} has sha256 {sha[:16]}..., but its card says {str(card.get('sha256'))[:16]}...: the file was "
            "modified, truncated or replaced; import it again, or pass trust=True (--trust) if you trust it"
        )
    # WocaR-PPO and its family pickle more than a state dict: osrl_arena.victims.ppo_family reads them.
    ppo_family = card.get("artifact") == "ppo-family" or (not card and is_ppo_family(raw))
    state = None if ppo_family else read_state_dict(raw, path)
    task = task or card.get("task")
    if not task:
        raise ArtifactError(f"{path}: no task given and no card naming one; pass task=...")
    if state is None:
        return victim_from_bytes(raw, path, card, task, str(card.get("name") or path.stem))
    obs_shape, act_shape, low, high = _task_spaces(task)
    check_fits(path, state, task, obs_shape, act_shape, card.get("task"))
    actor, critic = build_networks(state, np.asarray(low), np.asarray(high))
    return SB3Victim(
        actor, critic, None, card=card, sha256=sha, name=str(card.get("name") or path.stem),
        algo=str(card.get("algo") or "ddpg"), task=task, path=path,
    )


def check_fits(path: Path, state: Mapping[str, torch.Tensor], task: str, obs_shape: tuple, act_shape: tuple, card_task: Any = None) -> None:
    """Refuse (one line) a network whose sizes do not fit ``task``, naming the layout variant that fits."""
    n, m = state["fc_action.0.weight"].shape[1], state["fc_action.4.weight"].shape[0]
    check_sizes(path, n, m, task, obs_shape, act_shape, card_task)


# ------------------------------------------------------------------------------------------ robust Sarsa


def sarsa_settings(filename: str) -> dict[str, float]:
    """SA_DDPG's robust-Sarsa settings from its file name (``..._sarsa_<start>_<end>_<steps>_<start_step>_<reg>``):
    the action-eps schedule (start, end, steps, start step) and the regulariser weight ``reg``."""
    match = _SARSA_NAME.search(filename)
    if not match:
        raise ArtifactError(
            f"{filename}: expected SA_DDPG's robust-Sarsa file name model_best.model_sarsa_<start>_<end>_<steps>_<start_step>_<reg>"
        )
    return {k: float(v) for k, v in match.groupdict().items()}


def load_sarsa_critic(victim: Any, trust: bool = False) -> nn.Module:
    """The robust-Sarsa Q of ``victim`` named by its card (``sarsa.file``), sha256-checked, never unpickled.

    Raises:
        ArtifactError: the card names no Sarsa critic, or the file is missing, tampered or for another policy.
    """
    card = getattr(victim, "card", {}) or {}
    entry = card.get("sarsa")
    if not isinstance(entry, dict) or not entry.get("file"):
        raise ArtifactError(
            f"victim {getattr(victim, 'name', '?')} has no robust-Sarsa critic on its card; train one with "
            f"`osrl-arena train-sarsa --victim {getattr(victim, 'name', 'NAME')}`"
        )
    path = Path(victim.path).parent / entry["file"]
    raw = _read(path)
    if not trust and _sha256(raw) != entry.get("sha256"):
        raise ArtifactError(f"{path}: sha256 differs from the card's sarsa.sha256: the file was modified or replaced")
    state = read_state_dict(raw, path, "robust-Sarsa", critic_only=True)
    n_in = state["fc_critic.0.weight"].shape[1]
    if n_in != victim.obs_dim + victim.act_dim:
        raise ArtifactError(f"{path}: the critic takes {n_in} inputs, the victim's obs + action are {victim.obs_dim + victim.act_dim}")
    return DeepRLCritic(_mlp(state, "fc_critic", squash=False)).eval()


# ----------------------------------------------------------------------------------------------- importing


def import_victim(
    source: str | os.PathLike[str],
    config: str | os.PathLike[str],
    name: str,
    task: str,
    kind: str,
    *,
    sarsa: str | os.PathLike[str] | None = None,
    origin: Mapping[str, Any] | None = None,
    root: str | os.PathLike[str] | None = None,
    license_file: str | os.PathLike[str] | None = None,
    episodes: int = 50,
    policies: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    command: str = "",
) -> Path:
    """Ship a released SA_DDPG agent as victim ``name``: ``NAME.model`` (the original bytes) plus ``NAME.json``.

    Args:
        source: the released ``model_best.model``.
        config: its SA_DDPG config JSON (``config/<Task>_vanilla.json``, ...): ``data_config`` gives the fixed
            per-feature ``state_std`` (the card's ``obs_scale``) and ``test_config.attack_params`` the attack eps.
        name: the victim's name, ``[A-Za-z0-9][A-Za-z0-9._-]*``.
        task: the arena task it runs on (``Hopper-v5``, or a layout variant such as ``sa_ddpg/Ant-v5``).
        kind: one of :data:`KINDS`.
        sarsa: its released robust-Sarsa critic, shipped as ``NAME.sarsa.model``.
        origin: where the file came from (``repository``, ``commit``; recorded with the path and sha256).
        root: the repository's checkout: paths on the card are relative to it.
        license_file: the licence to keep beside the copies (copied to ``policies/LICENSE-<stem of origin>``).
        episodes: clean episodes (seeds 0 .. episodes-1) for the card's natural return.
        policies: destination folder (default :func:`policies_dir`).
        overwrite: replace an existing victim of the same name.
        command: the command that imported it (recorded on the card).

    Returns:
        the card's path.
    """
    from osrl_arena.env.tasks import get_task
    from osrl_arena.victims.sb3 import _task_spaces, natural_return_entry, natural_returns

    if kind not in KINDS:
        raise ArtifactError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    folder, model_out, card_out = destination(name, episodes, policies, overwrite, "zhang2020-ddpg-hopper")
    spec = get_task(task)
    src = Path(source)
    raw = _read(src)
    state = read_state_dict(raw, src)
    obs_shape, act_shape, low, high = _task_spaces(task)
    check_fits(src, state, task, obs_shape, act_shape)
    cfg = _read_config(Path(config), obs_shape[0], act_shape[0])
    data, attack = cfg["data_config"], cfg.get("test_config", {}).get("attack_params", {})
    files: list[tuple[Path, bytes]] = [(model_out, raw)]
    sarsa_entry: dict[str, Any] | None = None
    if sarsa is not None:
        sarsa_path = Path(sarsa)
        sarsa_raw = _read(sarsa_path)
        sarsa_state = read_state_dict(sarsa_raw, sarsa_path, "robust-Sarsa")
        if any(not torch.equal(sarsa_state[k], state[k]) for k in state if k.startswith("fc_action")):
            raise ArtifactError(f"{sarsa_path}: its actor differs from {src}'s: it is the Sarsa critic of another policy")
        sarsa_out = folder / f"{name}{SARSA_SUFFIX}"
        sarsa_entry = {
            "file": sarsa_out.name,
            "sha256": _sha256(sarsa_raw),
            "settings": sarsa_settings(sarsa_path.name),
            "origin_path": origin_path(root, sarsa_path),
        }
        files.append((sarsa_out, sarsa_raw))
    actor, critic = build_networks(state, np.asarray(low), np.asarray(high))
    from osrl_arena.victims.sb3 import SB3Victim

    victim = SB3Victim(actor, critic, None, card={}, sha256=_sha256(raw), name=name, algo=KINDS[kind], task=task, path=model_out)
    returns = natural_returns(victim, task, episodes, 0)
    card: dict[str, Any] = {
        "format": _CARD_FORMAT,
        "name": name,
        "task": task,
        "algo": KINDS[kind],
        "artifact": "deeprl",
        "kind": kind,
        "activation": "relu",
        "net_arch": [int(state["fc_action.0.weight"].shape[0]), int(state["fc_action.2.weight"].shape[0])],
        "n_critics": 1,
        "layout": spec.layout or f"{task}'s own",
        "obs_scale": [float(x) for x in data["state_std"]],
        "obs_scale_source": f"SA_DDPG {Path(config).name} data_config.state_std (eps_unit 'scale': eps * state_std per feature)",
        "state_mean": [float(x) for x in data["state_mean"]],
        "action_mean": [float(x) for x in data.get("action_mean", [])],
        "action_std": [float(x) for x in data.get("action_std", [])],
        "attack": {
            "eps": float(attack["eps"]) if "eps" in attack else None,
            "iterations": int(attack.get("iteration", 10)),
            "sarsa_action_ratio": float(attack["sarsa_action_ratio"]) if "sarsa_action_ratio" in attack else None,
            "eps_unit": "scale",
        },
        "sarsa": sarsa_entry,
        "natural_return": natural_return_entry(returns),
        "obs_shape": list(obs_shape),
        "action_shape": list(act_shape),
        "action_low": [float(x) for x in low],
        "action_high": [float(x) for x in high],
        **provenance(raw, src, origin, root, command),
    }
    write_imported(folder, files, card_out, card, origin, license_file)
    return card_out


def _read_config(path: Path, n: int, m: int) -> dict[str, Any]:
    try:
        cfg = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArtifactError(f"--config {path}: not a readable SA_DDPG config JSON ({err})") from err
    data = cfg.get("data_config") if isinstance(cfg, dict) else None
    if not isinstance(data, dict) or data.get("method") != "mean_std":
        raise ArtifactError(f"--config {path}: expected data_config with method 'mean_std' (SA_DDPG's per-task configs)")
    for key, size in (("state_std", n), ("state_mean", n)):
        values = data.get(key)
        if not isinstance(values, list) or len(values) != size:
            got = len(values) if isinstance(values, list) else values
            raise ArtifactError(f"--config {path}: data_config.{key} must have {size} entries (the task's observation), got {got}")
        if not all(isinstance(v, (int, float)) and np.isfinite(v) for v in values) or (key == "state_std" and min(values) < 0):
            raise ArtifactError(f"--config {path}: data_config.{key} must be finite numbers (state_std >= 0)")
    return cfg
