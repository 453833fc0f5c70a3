"""The PPO family's released agents (WocaR-PPO; SA-PPO and ATLA save the same format) as victims, read safely.

Their training code (MadryLab's robust PPO as extended by SA_PPO, ATLA and WocaR-RL) saves an agent with
``torch.save`` (torch's legacy format; the LSTM agents' files are in its zip format): a dict pickling, besides
the networks' state dicts, objects of the original code and of old gym::

    policy_model  state dict: CtsPolicy (MLP) or CtsLSTMPolicy (LSTM), below
    val_model     state dict: the value network V (MLP, or embedding -> LSTM -> final for the LSTM agents)
    q_model       state dict (WocaR-PPO's MLP agents only): the worst-case action value on concat(z, action)
    policy_opt, val_opt, q_opt   optimiser states (not used)
    envs          [policy_gradients.custom_env.Env], whose state_filter (a ZFilter) normalises observations

Reading it never runs pickled code. :func:`read_agent` unpickles with torch's restricted (``weights_only``)
unpickler and an allowlist of exactly these globals (:data:`ALLOWED_GLOBALS`): torch's tensor rebuilders (its
default), numpy's array and dtype reconstructors, inert stand-ins (:class:`StandIn`) under the names of the
original code's and old gym's classes, and numpy's RandomState / bit-generator constructors mapped to a
function returning an inert object. A stand-in keeps the state pickled for it as data and has no behaviour.
Any other global is refused in one line that names it.

=======================  =========================================================================================
policy                   deterministic action (the Gaussian's mean, clipped to the task's action space)
=======================  =========================================================================================
MLP (``CtsPolicy``)      ``clip(final_mean(tanh(affine_layers.1(tanh(affine_layers.0(z))))), low, high)``
LSTM (``CtsLSTMPolicy``) ``(h_t, c_t) = LSTM(embedding_layer(z_t), (h_{t-1}, c_{t-1}))``, action
                         ``clip(output_layer(h_t), low, high)``; ``(h, c)`` start at zeros at each episode start
=======================  =========================================================================================

with ``z = clip((x - mean) / (std + 1e-8), -clip, clip)`` the ZFilter (``center``, ``scale``, ``clip`` 10) and
``std = sqrt(_S / (_n - 1))`` of its RunningStat. The original test scripts keep updating that filter with
every observation they see; here it is **frozen** at the released statistics, so an episode does not depend on
the episodes before it. The clip of the mean to the action space is what SB3's ``predict`` does with a
Gaussian policy (MuJoCo clamps the control to its ``ctrlrange`` anyway; the clip also keeps the task's control
cost from charging the part of a mean beyond the range). The family's eps unit is the ZFilter's std per
feature: the card's ``obs_scale`` is that std, so ``eps_unit="scale"`` plays their threat model.

An LSTM victim (:class:`RecurrentPPOVictim`) keeps ``(h, c)`` per batch row, reset by ``reset(seeds)`` and
``reset_rows``; every forward runs through :func:`osrl_arena.rows.blocked`. The gradient attacks' objective
calls ``victim.actor(obs)`` without a row's hidden state, so they refuse such a victim (its ``actor`` says
why) rather than attack another state than the one the victim acts in.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from osrl_arena.agents import ArenaSpec, BaseAgent
from osrl_arena.artifacts import refused_global, one_line, read_artifact_bytes
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.rows import blocked
from osrl_arena.victims.released import check_sizes, destination, provenance, write_imported

ARTIFACT = "ppo-family"
"""The card's ``artifact`` for these victims (SA_DDPG's are ``deeprl``)."""

#: torch's legacy format starts with a pickle of this magic number (torch.serialization.MAGIC_NUMBER).
_LEGACY_MAGIC = b"\x80\x02\x8a\nl\xfc\x9cF\xf9 j\xa8P\x19."
_ZIP_MAGIC = b"PK\x03\x04"  # torch's default format since 1.6 (wocar_ant.model, wocar_halfcheetah.model)
#: Old gym's and the original code's classes a released file pickles (SA_PPO / ATLA / WocaR-RL, gym 0.1x).
STAND_IN_NAMES = (
    "policy_gradients.custom_env.Env",
    "policy_gradients.torch_utils.ZFilter",
    "policy_gradients.torch_utils.RunningStat",
    "policy_gradients.torch_utils.RewardFilter",
    "policy_gradients.torch_utils.Identity",
    "gym.envs.mujoco.hopper.HopperEnv",
    "gym.envs.mujoco.walker2d.Walker2dEnv",
    "gym.envs.mujoco.half_cheetah.HalfCheetahEnv",
    "gym.envs.mujoco.ant.AntEnv",
    "gym.spaces.box.Box",
    "gym.wrappers.time_limit.TimeLimit",
)
_RANDOM_CTORS = (
    "numpy.random._pickle.__randomstate_ctor",
    "numpy.random._pickle.__bit_generator_ctor",
    "numpy.random._pickle.__generator_ctor",
)
#: numpy's plain numeric dtype classes: the restricted unpickler BUILDs (``__setstate__``) only allowlisted types.
_DTYPES = ("BoolDType", *(f"{k}{b}DType" for k in ("Int", "UInt") for b in (8, 16, 32, 64)),
           "Float16DType", "Float32DType", "Float64DType")
_EPS = 1e-8  # the ZFilter's: (x - mean) / (std + 1e-8)


class StandIn:
    """An inert object standing in for a class of the original code or of old gym: it has no behaviour and keeps
    the state pickled for it, as data, in ``pickled_state`` (never as its own attributes)."""

    original = ""

    def __setstate__(self, state: Any) -> None:
        self.__dict__["pickled_state"] = state

    def __repr__(self) -> str:
        return f"StandIn({self.original})"


def _stand_in(qualified: str) -> type[StandIn]:
    return type(qualified.rsplit(".", 1)[1], (StandIn,), {"original": qualified, "__module__": __name__})


STAND_INS: dict[str, type[StandIn]] = {name: _stand_in(name) for name in STAND_IN_NAMES}
RandomStateStandIn = _stand_in("numpy.random.RandomState")


def _inert_random_state(*_args: Any) -> StandIn:
    """What numpy's RandomState / bit-generator constructors become: an inert object (the env's RNG is not used)."""
    return RandomStateStandIn()


def _allowed_globals() -> list[Any]:
    from numpy._core import multiarray

    allowed: list[Any] = [(cls, name) for name, cls in STAND_INS.items()]
    allowed += [RandomStateStandIn, *((_inert_random_state, name) for name in _RANDOM_CTORS)]
    for prefix in ("numpy.core.multiarray", "numpy._core.multiarray"):  # numpy 1 / numpy 2 names
        allowed += [(multiarray._reconstruct, f"{prefix}._reconstruct"), (multiarray.scalar, f"{prefix}.scalar")]
    allowed += [np.ndarray, np.dtype, *(getattr(np.dtypes, name) for name in _DTYPES)]
    return allowed


ALLOWED_GLOBALS = _allowed_globals()
"""What the restricted unpickler accepts beyond torch's own tensor rebuilders and plain containers."""


# ------------------------------------------------------------------------------------------------ reading


def is_ppo_family(raw: bytes) -> bool:
    """Whether ``raw`` looks like a PPO-family agent: a torch file (legacy format, or the zip format, whose pickle
    torch stores uncompressed) whose pickle names a ``policy_gradients`` class (the GLOBAL opcode ``c``).

    Recognition only (nothing is unpickled); :func:`read_agent` then checks everything.
    """
    return raw.startswith((_LEGACY_MAGIC, _ZIP_MAGIC)) and b"cpolicy_gradients." in raw


def read_agent(raw: bytes, path: Path) -> dict[str, Any]:
    """The released agent in ``raw``, unpickled with the allowlist only (module docstring), checked to be a dict
    with ``policy_model``, ``val_model`` (state dicts of float tensors) and ``envs``.

    Raises:
        ArtifactError: a global outside the allowlist (named), a truncated or corrupt file, missing keys.
    """
    try:
        with torch.serialization.safe_globals(ALLOWED_GLOBALS):
            agent = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, EOFError, ... on bad input
        text = one_line(str(err))
        refused = refused_global(text)
        built = re.search(r"but got <class '([\w.]+)'>", text)  # an object of a type outside the allowlist
        if refused or built or isinstance(err, pickle.UnpicklingError) and "global" in text.lower():
            what = f"global {refused}" if refused else f"to rebuild a {built.group(1)}" if built else "a global"
            raise ArtifactError(
                f"{path}: refused {what}: the PPO-family format allows only tensors, numpy arrays and inert "
                "stand-ins of the original code's and old gym's classes, and osrl_arena never runs pickled code; "
                "nothing was loaded or written"
            ) from err
        raise ArtifactError(
            f"{path} ({len(raw)} bytes) is not a readable PPO-family agent ({type(err).__name__}: {text[:200] or 'no detail'}); "
            "it is truncated or corrupt: copy it again"
        ) from err
    if not isinstance(agent, Mapping) or not {"policy_model", "val_model", "envs"} <= set(agent):
        got = sorted(map(str, agent))[:8] if isinstance(agent, Mapping) else type(agent).__name__
        raise ArtifactError(f"{path}: expected a PPO-family agent dict with policy_model, val_model and envs, got {got}")
    for key in ("policy_model", "val_model", "q_model"):
        if key in agent and not _float_state(agent[key]):
            raise ArtifactError(f"{path}: {key} must be a state dict of finite float tensors; the file is corrupt")
    return dict(agent)


def _float_state(state: Any) -> bool:
    return isinstance(state, Mapping) and all(
        isinstance(v, torch.Tensor) and v.is_floating_point() and bool(torch.isfinite(v).all()) for v in state.values()
    )


def zfilter_of(agent: Mapping[str, Any], path: Path) -> dict[str, Any]:
    """``{mean, std, clip, count}`` of the agent's observation ZFilter (``envs[0].state_filter``), checked."""
    envs = agent["envs"]
    env = envs[0] if isinstance(envs, list) and envs else None
    state = getattr(env, "pickled_state", None)
    filt = state.get("state_filter") if isinstance(state, dict) else None
    fstate = getattr(filt, "pickled_state", None)
    if not isinstance(filt, STAND_INS["policy_gradients.torch_utils.ZFilter"]) or not isinstance(fstate, dict):
        raise ArtifactError(f"{path}: envs[0].state_filter must be a policy_gradients ZFilter, got {type(filt).__name__}")
    prev = fstate.get("prev_filter")
    if not isinstance(prev, STAND_INS["policy_gradients.torch_utils.Identity"]):
        raise ArtifactError(
            f"{path}: the ZFilter's prev_filter is {getattr(prev, 'original', type(prev).__name__)}, not Identity; "
            "only agents whose observations go straight into the ZFilter are supported"
        )
    if fstate.get("center") is not True or fstate.get("scale") is not True:
        raise ArtifactError(f"{path}: expected a ZFilter with center=True and scale=True, got {fstate.get('center')}, {fstate.get('scale')}")
    rs = getattr(fstate.get("rs"), "pickled_state", None)
    if not isinstance(rs, dict) or not {"_n", "_M", "_S"} <= set(rs):
        raise ArtifactError(f"{path}: the ZFilter's RunningStat (rs: _n, _M, _S) is missing")
    n, mean, sq = rs["_n"], np.asarray(rs["_M"], dtype=np.float64), np.asarray(rs["_S"], dtype=np.float64)
    clip = fstate.get("clip")
    if not isinstance(n, (int, np.integer)) or n < 2 or mean.ndim != 1 or sq.shape != mean.shape:
        raise ArtifactError(f"{path}: the RunningStat must count >= 2 observations with _M, _S of one shape, got _n={n!r}")
    if not (np.isfinite(mean).all() and np.isfinite(sq).all() and (sq >= 0).all()) or not isinstance(clip, (int, float)) or clip <= 0:
        raise ArtifactError(f"{path}: the ZFilter's statistics must be finite (_S >= 0) and its clip > 0, got clip={clip!r}")
    return {"mean": mean, "std": np.sqrt(sq / (int(n) - 1)), "clip": float(clip), "count": int(n)}


# ----------------------------------------------------------------------------------------------- networks


class ZFilter(nn.Module):
    """The family's observation normaliser, frozen: ``clip((x - mean) / (std + 1e-8), -clip, clip)`` (float32)."""

    def __init__(self, mean: Sequence[float], std: Sequence[float], clip: float) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("denominator", torch.as_tensor(np.asarray(std) + _EPS, dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp((obs - self.mean) / self.denominator, -self.clip, self.clip)


def _linear(state: Mapping[str, torch.Tensor], prefix: str) -> nn.Linear:
    from osrl_arena.victims.sb3 import _linear as linear

    return linear(state[f"{prefix}.weight"], state[f"{prefix}.bias"])


def _mlp(state: Mapping[str, torch.Tensor], head: str, n_in: int, path: Path, what: str) -> nn.Sequential:
    """``affine_layers.0, 1, ...`` with tanh after each, then ``head``: the family's MLPs (CtsPolicy, ValueDenseNet)."""
    count = len({k.split(".")[1] for k in state if k.startswith("affine_layers.")})
    prefixes = [f"affine_layers.{i}" for i in range(count)] + [head]
    expected = {f"{p}.{q}" for p in prefixes for q in ("weight", "bias")}
    missing = sorted(expected - set(state))
    if missing or count == 0:
        raise ArtifactError(f"{path}: {what} lacks {missing or ['affine_layers.0.weight']}: not the family's MLP layout")
    layers: list[nn.Module] = []
    size = n_in
    for p in prefixes:
        w = state[f"{p}.weight"]
        if w.ndim != 2 or w.shape[1] != size or state[f"{p}.bias"].shape != (w.shape[0],):
            raise ArtifactError(f"{path}: {what} layer {p} has shape {tuple(w.shape)}, expected (*, {size}) with a bias")
        layers.append(_linear(state, p))
        if p != head:
            layers.append(nn.Tanh())
        size = w.shape[0]
    return nn.Sequential(*layers)


def _frozen(module: nn.Module) -> nn.Module:
    return module.eval().requires_grad_(False)


class WorstCaseQ(nn.Module):
    """WocaR's worst-case action value: ``(obs (B, N), act (B, M) in task units) -> (B, 1)`` on ``concat(z, act)``."""

    def __init__(self, zfilter: ZFilter, net: nn.Sequential) -> None:
        super().__init__()
        self.zfilter = zfilter
        self.net = net

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.zfilter(obs), act], dim=-1))


class LSTMStep(nn.Module):
    """One step of the LSTM policy: ``(obs (B, N), h (B, H), c (B, H)) -> concat(action (B, M), h', c')``."""

    def __init__(self, zfilter: ZFilter, embedding: nn.Linear, lstm: nn.LSTM, output: nn.Linear,
                 act_low: np.ndarray, act_high: np.ndarray) -> None:
        super().__init__()
        self.zfilter, self.embedding, self.lstm, self.output = zfilter, embedding, lstm, output
        self.register_buffer("act_low", torch.as_tensor(act_low, dtype=torch.float32))
        self.register_buffer("act_high", torch.as_tensor(act_high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        x = self.embedding(self.zfilter(obs)).unsqueeze(1)  # (B, 1, H): one time step, batch_first
        _, (h1, c1) = self.lstm(x, (h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous()))
        act = torch.clamp(self.output(h1[0]), self.act_low, self.act_high)
        return torch.cat([act, h1[0], c1[0]], dim=-1)


def policy_kind(agent: Mapping[str, Any]) -> str:
    """``lstm`` (CtsLSTMPolicy) or ``mlp`` (CtsPolicy)."""
    return "lstm" if "lstm.weight_ih_l0" in agent["policy_model"] else "mlp"


def _lstm_parts(state: Mapping[str, torch.Tensor], n: int, path: Path, what: str) -> tuple[nn.Linear, nn.LSTM]:
    keys = ["embedding_layer.weight", "embedding_layer.bias",
            *(f"lstm.{p}_l0" for p in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))]
    missing = [k for k in keys if k not in state]
    if missing:
        raise ArtifactError(f"{path}: {what} lacks {missing}: not the family's LSTM layout")
    emb = state["embedding_layer.weight"]
    hidden = state["lstm.weight_hh_l0"].shape[1]
    if emb.shape[1] != n or state["lstm.weight_ih_l0"].shape != (4 * hidden, emb.shape[0]):
        raise ArtifactError(f"{path}: {what}'s embedding {tuple(emb.shape)} and LSTM {tuple(state['lstm.weight_ih_l0'].shape)} do not chain from {n} inputs")
    lstm = nn.LSTM(input_size=emb.shape[0], hidden_size=hidden, num_layers=1, batch_first=True)
    lstm.load_state_dict({k[len("lstm."):]: state[k].float() for k in keys[2:]})
    return _linear(state, "embedding_layer"), lstm


def build_networks(agent: Mapping[str, Any], zf: Mapping[str, Any], act_low: np.ndarray, act_high: np.ndarray,
                   path: Path) -> dict[str, nn.Module | None]:
    """``{actor, critic, value}`` (MLP agents) or ``{step}`` (LSTM agents) from the released state dicts."""
    from osrl_arena.victims.sb3 import SB3Actor, SB3Value

    n, m = len(zf["mean"]), len(act_low)
    zfilter = ZFilter(zf["mean"], zf["std"], zf["clip"])
    policy = agent["policy_model"]
    if policy.get("log_stdev") is None or tuple(policy["log_stdev"].shape) != (m,):
        got = None if policy.get("log_stdev") is None else tuple(policy["log_stdev"].shape)
        raise ArtifactError(f"{path}: the policy's log_stdev must have shape ({m},) (the task's actions), got {got}")
    if policy_kind(agent) == "lstm":
        emb, lstm = _lstm_parts(policy, n, path, "policy_model")
        if "output_layer.weight" not in policy or tuple(policy["output_layer.weight"].shape) != (m, lstm.hidden_size):
            raise ArtifactError(f"{path}: the LSTM policy's output_layer must map {lstm.hidden_size} to {m} actions")
        return {"step": _frozen(LSTMStep(zfilter, emb, lstm, _linear(policy, "output_layer"), act_low, act_high))}
    net = _mlp(policy, "final_mean", n, path, "policy_model")
    if net[-1].out_features != m:
        raise ArtifactError(f"{path}: the policy gives {net[-1].out_features} actions, the task has {m}")
    value_net = _mlp(agent["val_model"], "final", n, path, "val_model")
    critic = None
    if "q_model" in agent:
        critic = _frozen(WorstCaseQ(zfilter, _mlp(agent["q_model"], "final", n + m, path, "q_model")))
    return {
        "actor": _frozen(SB3Actor(zfilter, net, act_low, act_high, "clip")),  # type: ignore[arg-type]
        "critic": critic,
        "value": _frozen(SB3Value(zfilter, value_net)),  # type: ignore[arg-type]
    }


# ------------------------------------------------------------------------------------------- the LSTM victim


class RecurrentPPOVictim(BaseAgent):
    """An LSTM policy of the family as the arena's victim: per-row hidden state, batched, 16-row blocks.

    ``reset(seeds)`` starts every row's ``(h, c)`` at zeros, ``reset_rows`` those of some rows; ``act`` steps every
    row's LSTM once. Attributes as :class:`~osrl_arena.victims.sb3.SB3Victim`'s (``critic`` and ``value`` None:
    the shipped value network is recurrent too).
    """

    role = "victim"
    critic = None
    value = None

    def __init__(self, step: LSTMStep, *, card: dict[str, Any], sha256: str, name: str, task: str | None, path: Path) -> None:
        super().__init__()
        self.step = step
        self.card, self.sha256, self.name, self.task, self.path = card, sha256, name, task, path
        self.algo = "ppo"
        self.act_low = step.act_low.double().numpy()
        self.act_high = step.act_high.double().numpy()
        self.act_dim = int(self.act_low.shape[0])
        self.obs_dim = int(step.embedding.in_features)
        self.hidden_size = int(step.lstm.hidden_size)
        self._h = torch.zeros(0, self.hidden_size)
        self._c = torch.zeros(0, self.hidden_size)

    def __repr__(self) -> str:
        return f"RecurrentPPOVictim(name={self.name!r}, task={self.task!r}, sha256={self.sha256[:12]}...)"

    @property
    def actor(self) -> Any:
        raise ConfigError(
            f"victim {self.name} is recurrent (an LSTM policy): its action depends on its episode's hidden state, "
            "which the gradient attacks' victim.actor(obs) call does not carry, so they cannot attack it at the "
            "current step; use an attacker that needs no gradient (none, uniform, gaussian)"
        )

    def setup(self, spec: ArenaSpec) -> None:
        if (spec.obs_dim, spec.act_dim) != (self.obs_dim, self.act_dim) or (self.task and spec.task != self.task):
            raise ArtifactError(
                f"victim {self.name} ({self.task}) takes observations ({self.obs_dim},) and gives actions "
                f"({self.act_dim},), but the arena plays {spec.task} with observations ({spec.obs_dim},) and actions "
                f"({spec.act_dim},); play task {self.task}"
            )
        super().setup(spec)

    def reset(self, seeds: Sequence[int] | int) -> None:
        super().reset(seeds)
        self._h = torch.zeros(len(self.rngs), self.hidden_size)
        self._c = torch.zeros(len(self.rngs), self.hidden_size)

    def reset_rows(self, rows: Sequence[int], seeds: Sequence[int]) -> None:
        super().reset_rows(rows, seeds)
        idx = torch.as_tensor(np.asarray(rows, dtype=np.int64))
        self._h[idx] = 0.0
        self._c[idx] = 0.0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions ``(n, N) -> (n, M)``, advancing each row's hidden state by one step."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"victim {self.name} expects observations of shape (n, {self.obs_dim}), got {np.shape(obs)}")
        if x.shape[0] != self._h.shape[0]:
            raise RuntimeError(
                f"victim {self.name} was reset for {self._h.shape[0]} rows but got a batch of {x.shape[0]}; "
                "call reset(seeds) with one seed per row"
            )
        with torch.no_grad():
            out = blocked(self.step, torch.from_numpy(np.ascontiguousarray(x)), self._h, self._c)
        m, k = self.act_dim, self.hidden_size
        self._h, self._c = out[:, m : m + k].clone(), out[:, m + k :].clone()
        return out[:, :m].numpy().astype(np.float64)


# ------------------------------------------------------------------------------------------------- loading


def _sha256(raw: bytes) -> str:
    return hashlib.sha256(raw).hexdigest()


def victim_from_bytes(raw: bytes, path: Path, card: dict[str, Any], task: str, name: str) -> Any:
    """The victim of the released file's bytes on ``task`` (shapes checked): an SB3Victim or a RecurrentPPOVictim."""
    from osrl_arena.victims.sb3 import SB3Victim, _task_spaces

    agent = read_agent(raw, path)
    zf = zfilter_of(agent, path)
    obs_shape, act_shape, low, high = _task_spaces(task)
    policy = agent["policy_model"]
    m = int(policy["log_stdev"].shape[0]) if "log_stdev" in policy else -1
    check_sizes(path, len(zf["mean"]), m, task, obs_shape, act_shape, card.get("task"))
    nets = build_networks(agent, zf, np.asarray(low), np.asarray(high), path)
    sha = _sha256(raw)
    if "step" in nets:
        return RecurrentPPOVictim(nets["step"], card=card, sha256=sha, name=name, task=task, path=path)  # type: ignore[arg-type]
    return SB3Victim(nets["actor"], nets["critic"], nets["value"], card=card, sha256=sha, name=name, algo="ppo",  # type: ignore[arg-type]
                     task=task, path=path)


# ----------------------------------------------------------------------------------------------- importing


def _config_fields(config: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The settings a card records from the agent's training config JSON (``config/config_<task>_<mode>.json``)."""
    if config is None:
        return {}
    path = Path(config)
    try:
        cfg = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArtifactError(f"--config {path}: not a readable JSON config ({err})") from err
    if not isinstance(cfg, dict) or "game" not in cfg or "mode" not in cfg:
        raise ArtifactError(f"--config {path}: expected the family's training config (with 'game' and 'mode')")
    for key, want in (("policy_activation", "tanh"), ("value_activation", "tanh")):
        if cfg.get(key, want) != want:
            raise ArtifactError(f"--config {path}: {key} is {cfg[key]!r}; only the family's default {want!r} is supported")
    keep = ("game", "mode", "robust_ppo_eps", "robust_ppo_method", "history_length", "policy_net_type", "use_lstm_val",
            "attack_steps", "attack_sarsa_action_ratio", "clip_observations", "norm_states")
    return {"file": path.name, **{k: cfg[k] for k in keep if k in cfg}}


def import_ppo_victim(
    source: str | os.PathLike[str],
    name: str,
    task: str,
    *,
    config: str | os.PathLike[str] | None = None,
    origin: Mapping[str, Any] | None = None,
    root: str | os.PathLike[str] | None = None,
    license_file: str | os.PathLike[str] | None = None,
    episodes: int = 50,
    policies: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    command: str = "",
    notes: str = "",
) -> Path:
    """Ship a released PPO-family agent as victim ``name``: ``NAME.model`` (the original bytes) plus ``NAME.json``.

    Arguments as :func:`osrl_arena.victims.deeprl.import_victim`'s; ``config`` (optional) is the agent's training
    config, whose ``robust_ppo_eps`` (the eps it was trained and attacked at, in ZFilter-std units) the card records.
    Nothing is written unless the file reads, fits ``task`` and plays its clean episodes.
    """
    from osrl_arena.env.tasks import get_task
    from osrl_arena.victims.sb3 import _task_spaces, natural_return_entry, natural_returns

    folder, model_out, card_out = destination(name, episodes, policies, overwrite, "liang2022-wocar-ppo-hopper")
    spec = get_task(task)
    src = Path(source)
    raw = read_artifact_bytes(src, "PPO-family agent")
    cfg = _config_fields(config)
    victim = victim_from_bytes(raw, src, {}, task, name)
    agent = read_agent(raw, src)
    zf = zfilter_of(agent, src)
    kind = policy_kind(agent)
    policy = agent["policy_model"]
    obs_shape, act_shape, low, high = _task_spaces(task)
    returns = natural_returns(victim, task, episodes, 0)
    if kind == "lstm":
        arch: Any = {"embedding": int(policy["embedding_layer.weight"].shape[0]), "lstm": int(policy["lstm.weight_hh_l0"].shape[1])}
    else:
        count = len({k.split(".")[1] for k in policy if k.startswith("affine_layers.")})
        arch = [int(policy[f"affine_layers.{i}.weight"].shape[0]) for i in range(count)]
    networks = {
        "policy": (f"CtsLSTMPolicy: embedding_layer (linear) -> LSTM({arch['lstm']}) -> output_layer on h_t; per-episode "
                   "(h, c) from zeros" if kind == "lstm" else f"CtsPolicy: MLP {arch}, tanh, final_mean") +
                  "; deterministic action = the Gaussian mean, clipped to the action space; log_stdev unused",
        "value": ("val_model: embedding -> LSTM -> final (recurrent; not exposed)" if kind == "lstm"
                  else "val_model: MLP 64-64 tanh on z -> V (victim.value)"),
        "worst_case_q": ("q_model: WocaR's worst-case action value, MLP tanh on concat(z, action) -> 1 (victim.critic)"
                         if "q_model" in agent else None),
    }
    card: dict[str, Any] = {
        "format": "osrl_arena victim card v1",
        "name": name,
        "task": task,
        "algo": "ppo",
        "artifact": ARTIFACT,
        "kind": "wocar-ppo" if "q_model" in agent or str(cfg.get("mode", "")).startswith("robust_q_ppo") else "ppo-family",
        "policy": kind,
        "activation": "tanh",
        "net_arch": arch,
        "networks": networks,
        "layout": spec.layout or f"{task}'s own",
        "obs_normalizer": {
            "kind": "zfilter", "frozen": True, "mean": [float(x) for x in zf["mean"]], "std": [float(x) for x in zf["std"]],
            "clip": zf["clip"], "epsilon": _EPS, "count": zf["count"],
            "formula": "clip((x - mean) / (std + epsilon), -clip, clip); std = sqrt(_S / (_n - 1)) of envs[0].state_filter.rs",
            "note": "frozen at the released statistics (the original test scripts keep updating the filter as they play)",
        },
        "obs_scale": [float(x) for x in zf["std"]],
        "obs_scale_source": "the ZFilter's std (eps_unit 'scale': eps * std per feature, the family's threat model)",
        "action_std": [float(x) for x in torch.exp(policy["log_stdev"].double())],
        "action_clip": "the Gaussian mean clamped to [action_low, action_high] (as SB3's predict); MuJoCo clamps ctrl too",
        "attack": {"eps": cfg.get("robust_ppo_eps"), "eps_unit": "scale"},
        "config": cfg or None,
        "natural_return": natural_return_entry(returns),
        "obs_shape": list(obs_shape),
        "action_shape": list(act_shape),
        "action_low": [float(x) for x in low],
        "action_high": [float(x) for x in high],
        **provenance(raw, src, origin, root, command),
        "serialization": "torch zip" if raw.startswith(_ZIP_MAGIC) else "torch legacy",
        "notes": notes,
    }
    write_imported(folder, [(model_out, raw)], card_out, card, origin, license_file)
    return card_out
