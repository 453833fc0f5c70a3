"""Named, versioned shield configurations, and :func:`make_shield`.

A preset is a :class:`ShieldPreset` (no new classes): which defence, which dynamics model, which detector.
Ids are ``<name>-v<version>`` (``osrl-paper-v1``); the bare name means the latest version. A version is
bumped whenever a preset's behaviour (hence its scores) changes, as Gymnasium does for env ids.

============================  ==========  =======  ==============  ============  =====================================
preset                        model       norm     beta            replace       note
============================  ==========  =======  ==============  ============  =====================================
``passthrough``               -           -        -               -             no defence
``osrl-paper``                mlp         linf     eps/2           prediction    the paper (Sections 3.4, 4)
``osrl-linear``               linear      linf     eps/2           prediction    paper's linear f (Section 3.3)
``osrl-calibrated``           mlp         linf     1% clean FPR    prediction    beta from the dynamics card
``osrl-ensemble``             ensemble    linf     eps/2           prediction    k=5; blends where members disagree
``osrl-multistep``            multistep   linf     eps/2           prediction    f trained through 10-step rollouts
``osrl-projected``            mlp         linf     eps/2           projected     x^ projected onto [x~-eps, x~+eps]
``osrl-drift``                mlp         linf     1% clean FPR    anchored      + k-step anchor and CUSUM (drift.py)
``osrl-drift-paper``          mlp         linf     eps/2           anchored      the same tests, osrl-paper-v2's beta
``osrl-drift-projected``      mlp         linf     1% clean FPR    projected     osrl-drift, output in [x~-eps, x~+eps]
``osrl-paper-l2sq``           mlp         l2sq     eps/2           prediction    osrl-paper-v2 with Sec. 3.2's squared
                                                                                 L2: sum_i (d_i/scale_i)^2 > eps/2
``osrl-sim``                  sim         linf     eps/2           prediction    osrl-paper-v2 with the exact model
``osrl-sim-unsure``           sim         linf     eps/2           prediction    osrl-sim, rows the model flags as
                                                                                 inexact untested (x~ passes)
``osrl-sim-projected``        sim         linf     eps/2           projected     osrl-sim, x^ projected onto the eps-box
``osrl-drift-projected-sim``  sim         linf     1% clean FPR    projected     osrl-drift-projected, exact model
``osrl-oracle``               mlp         -        oracle          prediction    diagnostic: osrl-paper-v2 firing
                                                                                 exactly on the attacked steps
``osrl-oracle-sim``           sim         -        oracle          prediction    diagnostic: both oracles (exact
                                                                                 detection, exact model)
============================  ==========  =======  ==============  ============  =====================================

The ``oracle`` presets (every preset with the word ``oracle`` in its name, and only those) are diagnostics,
not defences: they read the arena's attacked flag (:attr:`OSRLShield.reads_attacked`), which no deployed
shield has. ``osrl-oracle`` measures the learned model's prediction without any detection error (issue 27's
"prediction half"); ``osrl-oracle-sim`` is the most any OSRL-style shield can do. The leaderboard shows them
apart and never ranks them (:func:`osrl_arena.leaderboard.metrics.is_diagnostic`).

``osrl-paper-l2sq`` and ``  osrl-sim`` take ``osrl-paper`` apart (issue 27): the first changes only the
detection distance (the pa  per's Sec. 3.2 names the squared L2; its Sec. 3.4 writes ``|x - x^| > beta``, which
``osrl-paper`` reads per f  eature), the second only the model: ``sim``
(:class:`~osrl_arena.dynam  ics.sim.SimDynamics`), the task's own MuJoCo model stepped from the observation,
exact wherever the observa  tion determines the state, so its clean false alarms and its roll-forward error
are (nearly) zero. It boun  ds what any OSRL-style model can do, and is a real defence wherever a simulator of
the system exists (a digit  al twin). Its card is ``dyn-<victim>-sim`` (``train-dynamics --kind sim``).

``osrl-multistep`` and ``o  srl-projected`` are beyond the paper; both attack the compounding error its
Section 5 blames for OSRL'  s losses under high attack rates. The three ``drift`` presets
(:class:`~osrl_arena.shiel  ds.drift.DriftShield`, defence ``"drift"``) keep per-row memory against an
adaptive attacker that wal  ks the memoryless shield's roll-forward away from the truth from inside its
beta-ball; their CUSUM (on   the 1-step score in units of the card's calibrated beta), anchor scales and
thresholds come from the d  ynamics card (``calibration`` key :func:`~osrl_arena.shields.drift.drift_calibration_key`,
written by ``scripts/calib  rate_drift.py`` for a 1% clean false-alarm rate of the drift tests, with
``osrl-drift``'s 1-step te  st; ``osrl-drift-paper`` and ``osrl-drift-projected`` reuse that calibration, so
their clean rates are meas  ured, not calibrated).

Version History:  

* v1 (all): initial versio  ns.
* ``osrl-paper-v2``: the f  irst observation is compared with the data's mean initial observation at
  ``beta_first="init-sprea  d"`` (per feature the larger of eps/2 and twice the spread of initial states). v1 used
  beta = eps/2 there too,   which with eps in the paper's units (``eps_unit="scale"``: a few hundredths of a
  feature's std) fires on   the initial-state noise of a clean episode and leaves the victim on a drifting
  prediction. (Passing x~_  0 unchecked instead, as Algorithm 2's "x_0 = initial state" might read, lets an
  attack on step 0 poison   every later prediction.)
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from osrl_arena.agents import BaseAgent, Mixture, Passthrough, is_mixture, parse_mixture
from osrl_arena.dynamics.artifact import artifact_stem, load_dynamics, policies_dir
from osrl_arena.dynamics.models import KINDS
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.shields import learned
from osrl_arena.shields.drift import DriftShield, drift_calibration_key
from osrl_arena.shields.osrl import DETECTION, FIRST_STEP, NORMS, REPLACE, UNSURE, OSRLShield


@dataclass(frozen=True)
class ShieldPreset:
    """One shield configuration.

    Attributes:
        name: the preset's name (without version).
        version: bumped when behaviour changes.
        defence: ``"osrl"``, ``"drift"`` (:class:`~osrl_arena.shields.drift.DriftShield`) or ``"passthrough"``.
        model: dynamics kind (``linear``, ``mlp``, ``ensemble``, ``multistep``, ``sim``); unused by passthrough.
        norm: ``linf``, ``l2`` or ``l2sq`` (:func:`~osrl_arena.shields.osrl.exceed_score`).
        beta: ``"eps/2"``, ``"calibrated"`` or a number.
        target_fpr: the clean false-positive rate of a calibrated beta.
        first_step: ``mean`` or ``passthrough`` (see :class:`OSRLShield`).
        replace: ``prediction`` or ``projected``.
        gate: the ensemble gate: None, ``"auto"`` or a number.
        beta_first: the first step's threshold rule: None (= beta) or ``"init-spread"`` (see :class:`OSRLShield`).
        unsure: ``check`` or ``pass`` (rows the model flags as inexact are not tested; see :class:`OSRLShield`).
        detection: ``rule`` (the score against beta) or ``oracle`` (fire exactly on the attacked steps: a
            diagnostic; the preset's name must then hold the word ``oracle``, and only then).
        k: the drift defence's re-anchoring period (steps).
    """

    name: str
    version: int = 1
    defence: str = "osrl"
    model: str = "mlp"
    norm: str = "linf"
    beta: str | float = "eps/2"
    target_fpr: float = 0.01
    first_step: str = "mean"
    replace: str = "prediction"
    gate: str | float | None = None
    beta_first: str | None = None
    k: int = 10
    unsure: str = "check"
    detection: str = "rule"

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*", self.name) or re.search(r"-v\d+$", self.name):
            raise ConfigError(f"preset name must be lowercase words joined by '-' without a version, got {self.name!r}")
        if self.version < 1:
            raise ConfigError(f"version must be >= 1, got {self.version}")
        if self.defence not in ("osrl", "drift", "passthrough"):
            raise ConfigError(f"defence must be 'osrl', 'drift' or 'passthrough', got {self.defence!r}")
        if self.defence == "drift" and self.gate is not None:
            raise ConfigError("defence 'drift' has no ensemble gate: gate must be None")
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise ConfigError(f"k must be an integer >= 1, got {self.k!r}")
        checks = {"model": KINDS, "norm": NORMS, "first_step": FIRST_STEP, "replace": REPLACE, "unsure": UNSURE,
                  "detection": DETECTION}
        for field, allowed in checks.items():
            if getattr(self, field) not in allowed:
                raise ConfigError(f"{field} must be one of {', '.join(allowed)}, got {getattr(self, field)!r}")
        if isinstance(self.beta, str) and self.beta not in ("eps/2", "calibrated"):
            raise ConfigError(f"beta must be 'eps/2', 'calibrated' or a number, got {self.beta!r}")
        if not isinstance(self.beta, str) and not float(self.beta) >= 0:
            raise ConfigError(f"beta must be >= 0, got {self.beta}")
        if not 0.0 < self.target_fpr < 1.0:
            raise ConfigError(f"target_fpr must be in (0, 1), got {self.target_fpr}")
        if self.beta_first not in (None, "init-spread"):
            raise ConfigError(f"beta_first must be None or 'init-spread', got {self.beta_first!r}")
        if self.unsure != "check" and (self.model != "sim" or self.defence != "osrl"):
            raise ConfigError(f"unsure {self.unsure!r} needs model 'sim' and defence 'osrl', got {self.model!r}, {self.defence!r}")
        if self.gate is not None and self.model != "ensemble":
            raise ConfigError(f"gate needs model 'ensemble', got model {self.model!r}")
        if (self.detection == "oracle") != ("oracle" in self.name.split("-")):
            raise ConfigError(
                f"preset {self.name!r}: detection 'oracle' (a diagnostic) and the word 'oracle' in the name go "
                f"together, so tables can tell diagnostics from defences; got detection {self.detection!r}"
            )
        if self.detection == "oracle" and (self.defence != "osrl" or self.beta == "calibrated"):
            raise ConfigError(f"detection 'oracle' needs defence 'osrl' and no calibrated beta, got {self.defence!r}, beta {self.beta!r}")

    @property
    def diagnostic(self) -> bool:
        """An oracle preset: reads the arena's attacked flag, so it bounds defences and is not one."""
        return self.detection == "oracle"

    @property
    def id(self) -> str:
        return f"{self.name}-v{self.version}"

    @property
    def calibration_key(self) -> str:
        """Where a dynamics card keeps the calibrated beta for this detector."""
        return calibration_key(self.norm, self.replace, self.first_step, self.target_fpr)


def calibration_key(norm: str, replace: str, first_step: str, target_fpr: float) -> str:
    return f"norm={norm},replace={replace},first_step={first_step},target_fpr={target_fpr:g}"


PRESETS: dict[str, ShieldPreset] = {
    p.id: p
    for p in (
        ShieldPreset("passthrough", defence="passthrough"),
        ShieldPreset("osrl-paper"),
        ShieldPreset("osrl-paper", version=2, beta_first="init-spread"),
        ShieldPreset("osrl-linear", model="linear"),
        ShieldPreset("osrl-calibrated", beta="calibrated"),
        ShieldPreset("osrl-ensemble", model="ensemble", gate="auto"),
        ShieldPreset("osrl-multistep", model="multistep"),
        ShieldPreset("osrl-projected", replace="projected"),
        ShieldPreset("osrl-drift", defence="drift", beta="calibrated"),
        ShieldPreset("osrl-drift-paper", defence="drift", beta_first="init-spread"),
        ShieldPreset("osrl-drift-projected", defence="drift", beta="calibrated", replace="projected"),
        # Issue 27: the detection distance and the exact model, each apart.
        ShieldPreset("osrl-paper-l2sq", norm="l2sq", beta_first="init-spread"),
        ShieldPreset("osrl-sim", model="sim", beta_first="init-spread"),
        ShieldPreset("osrl-sim-unsure", model="sim", beta_first="init-spread", unsure="pass"),
        ShieldPreset("osrl-sim-projected", model="sim", beta_first="init-spread", replace="projected"),
        ShieldPreset("osrl-drift-projected-sim", defence="drift", model="sim", beta="calibrated", replace="projected"),
        # Issue 27's oracles (diagnostics): detection exact, and detection and prediction both exact.
        ShieldPreset("osrl-oracle", beta_first="init-spread", detection="oracle"),
        ShieldPreset("osrl-oracle-sim", model="sim", beta_first="init-spread", detection="oracle"),
    )
}


def get_preset(preset: str) -> ShieldPreset:
    """The preset with id ``preset`` (``osrl-paper-v1``) or the latest of name ``preset`` (``osrl-paper``)."""
    if preset in PRESETS:
        return PRESETS[preset]
    versions = [p for p in PRESETS.values() if p.name == preset]
    if versions:
        return max(versions, key=lambda p: p.version)
    names = sorted({p.name for p in PRESETS.values()} | set(PRESETS))
    close = difflib.get_close_matches(preset, names, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise ConfigError(f"unknown shield preset {preset!r}: expected one of {', '.join(sorted(PRESETS))}.{hint}")


def make_shield(preset_name: str, victim_name: str, *, directory: str | Path | None = None) -> BaseAgent:
    """The shield of a preset for a victim, with the victim's dynamics model from ``policies/``.

    Loads ``<dir>/dyn-<victim>-<model>.pt`` (``dir``: ``directory``, else ``$OSRL_ARENA_POLICIES``, else
    ``policies/``). A calibrated beta is read from the model's card (``calibration`` field, written by
    ``train-dynamics``).

    ``"mix(PRESET:WEIGHT,...)"`` builds a :class:`~osrl_arena.agents.Mixture` of shields: each episode is
    shielded by one of them, drawn by weight. ``"learned:PATH.zip"`` loads a
    :class:`~osrl_arena.shields.learned.LearnedShield` (trained with ``osrl-arena train-shield``).
    """
    if is_mixture(preset_name):
        members = parse_mixture(preset_name)
        return Mixture([make_shield(n, victim_name, directory=directory) for n, _ in members],
                       [w for _, w in members], name=preset_name.strip())
    if preset_name.startswith(learned.PREFIX):
        path = preset_name[len(learned.PREFIX):]
        if not path:
            raise ConfigError(f"a learned shield needs a path: '{learned.PREFIX}path/to/shield.zip'")
        return learned.load_learned_shield(path)
    preset = get_preset(preset_name)
    if preset.defence == "passthrough":
        shield: BaseAgent = Passthrough()
        shield.name = preset.id
        return shield
    stem = artifact_stem(victim_name, preset.model, directory if directory is not None else policies_dir())
    model, card = load_dynamics(stem)
    if preset.defence == "drift":
        return _drift_shield(preset, victim_name, stem, model, card)
    beta: Any = preset.beta
    beta_first: Any = preset.beta_first
    if beta == "calibrated":
        entry = (card.get("calibration") or {}).get(preset.calibration_key)
        if entry is None:
            raise ArtifactError(
                f"{stem}.json has no calibrated beta for {preset.calibration_key}; re-run "
                f"`osrl-arena train-dynamics --victim {victim_name} --kind {preset.model}` (it calibrates), "
                "or use OSRLShield(beta='calibrated', calibration_victim=...)"
            )
        beta, beta_first = entry["beta"], entry.get("beta_first")
    shield = OSRLShield(
        model, beta, preset.norm, beta_first=beta_first, first_step=preset.first_step, replace=preset.replace, gate=preset.gate,
        unsure=preset.unsure, detection=preset.detection, target_fpr=preset.target_fpr, task=card.get("task"),
        name=preset.id,
    )
    return shield


def shield_sha256(shield: Any) -> str:
    """What identifies a shield's files: its dynamics model's sha256, a learned shield's zip's, ``''`` for
    passthrough, and for a mixture ``NAME=SHA;...`` over its members (``NAME=`` where a member has none)."""
    if isinstance(shield, Mixture):
        return ";".join(f"{getattr(m, 'name', '')}={shield_sha256(m)}" for m in shield.members)
    dyn = getattr(shield, "dynamics", None)
    return str(getattr(dyn, "sha256", "") or getattr(shield, "sha256", "") or "")


def shield_id(name: str) -> str:
    """A shield name's id in result rows: a preset's versioned id (``osrl-paper`` -> ``osrl-paper-v2``), and
    mixtures and learned shields as named."""
    if is_mixture(name):
        return "mix(" + ",".join(f"{shield_id(n)}:{w:g}" for n, w in parse_mixture(name)) + ")"
    if name.startswith(learned.PREFIX):
        return name
    return get_preset(name).id


def _drift_shield(preset: ShieldPreset, victim_name: str, stem: Path, model: Any, card: dict) -> DriftShield:
    calibration = card.get("calibration") or {}
    base_key = calibration_key(preset.norm, "prediction", preset.first_step, preset.target_fpr)
    base = calibration.get(base_key)
    key = drift_calibration_key(preset.norm, preset.first_step, preset.k, preset.target_fpr)
    entry = calibration.get(key)
    if base is None or entry is None:
        missing = base_key if base is None else key
        raise ArtifactError(
            f"{stem}.json has no calibration {missing!r} (preset {preset.id}); run "
            f"`python scripts/calibrate_drift.py --victim {victim_name} --preset {preset.name}`"
            + (f" after `osrl-arena train-dynamics --victim {victim_name} --kind {preset.model}`" if base is None else "")
        )
    calibrated = preset.beta == "calibrated"
    return DriftShield(
        model, base["beta"] if calibrated else preset.beta, preset.norm, k=int(entry["k"]), sigma=entry["sigma"],
        anchor_c=entry["anchor_c"], drift=entry["drift"], h=entry["h"], beta_c=base["beta"], cap=entry["cap"],
        s_max=entry["s_max"], max_age=entry["max_age"],
        beta_first=base.get("beta_first") if calibrated else preset.beta_first, first_step=preset.first_step,
        replace=preset.replace, task=card.get("task"), name=preset.id,
    )


def calibrate_drift_card(
    victim_name: str,
    preset_name: str = "osrl-drift",
    *,
    episodes: int = 20,
    seed: int = 0,
    max_episode_steps: int | None = None,
    directory: str | Path | None = None,
    write: bool = True,
) -> dict:
    """Calibrate a drift preset's tests on clean episodes of the victim and (``write``) add the result to
    its dynamics card's ``calibration`` under :func:`~osrl_arena.shields.drift.drift_calibration_key`
    (no other field of the card changes). Needs the card's calibrated OSRL beta (the 1-step test and the
    CUSUM's scale). Returns the calibration (see :func:`~osrl_arena.shields.drift.calibrate_drift`)."""
    import numpy as np

    from osrl_arena.dynamics.artifact import update_card
    from osrl_arena.shields.drift import calibrate_drift
    from osrl_arena.victims import load_victim

    preset = get_preset(preset_name)
    if preset.defence != "drift":
        raise ConfigError(f"preset {preset.id} is not a drift preset (defence {preset.defence!r})")
    stem = artifact_stem(victim_name, preset.model, directory if directory is not None else policies_dir())
    model, card = load_dynamics(stem)
    calibration = dict(card.get("calibration") or {})
    base_key = calibration_key(preset.norm, "prediction", preset.first_step, preset.target_fpr)
    base = calibration.get(base_key)
    if base is None:
        raise ArtifactError(
            f"{stem}.json has no calibrated beta for {base_key}; run "
            f"`osrl-arena train-dynamics --victim {victim_name} --kind {preset.model}` first"
        )
    shield = DriftShield(
        model, base["beta"], preset.norm, k=preset.k, sigma=np.ones((2 * preset.k, model.obs_dim)), anchor_c=np.inf,
        drift=0.0, h=np.inf, beta_c=base["beta"], beta_first=base.get("beta_first"), first_step=preset.first_step,
        task=card.get("task"), name=preset.id,
    )
    result = calibrate_drift(
        shield, load_victim(victim_name), str(card["task"]), preset.target_fpr, episodes=episodes, seed=seed,
        max_episode_steps=max_episode_steps,
    )
    if write:
        calibration[drift_calibration_key(preset.norm, preset.first_step, preset.k, preset.target_fpr)] = result
        update_card(stem, calibration=calibration)
    return result
