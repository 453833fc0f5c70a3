"""Shields: defences that sit between the (possibly perturbed) observation and the victim.

OSRL (:class:`~osrl_arena.shields.osrl.OSRLShield`) is one class; its variants are presets
(:data:`~osrl_arena.shields.presets.PRESETS`), built for a victim by :func:`make_shield`::

    shield = make_shield("osrl-paper", "ddpg-invertedpendulum-s0")   # loads policies/dyn-<victim>-mlp.pt

:class:`~osrl_arena.shields.drift.DriftShield` (presets ``osrl-drift``, ``osrl-drift-paper``) adds per-row
memory against drift: an anchored k-step roll-forward and a CUSUM on OSRL's 1-step scores.
:class:`~osrl_arena.agents.Mixture` (``make_shield("mix(a:0.7,b:0.3)", victim)``) plays one member per
episode, drawn by weight: a mixed defence, as a zero-sum game's equilibrium has.
:class:`~osrl_arena.shields.learned.LearnedShield` (``make_shield("learned:PATH.zip", victim)``) is a policy
trained in the shield role view (``osrl-arena train-shield``).
"""

from osrl_arena.shields.drift import DriftShield, calibrate_drift
from osrl_arena.shields.learned import LearnedShield, load_learned_shield
from osrl_arena.shields.loop import LoopResult, calibrate_beta, detection_rates, run_episodes
from osrl_arena.shields.osrl import OSRLShield, exceed_score
from osrl_arena.shields.presets import PRESETS, ShieldPreset, calibration_key, get_preset, make_shield, shield_sha256

__all__ = [
    "OSRLShield", "exceed_score", "DriftShield", "calibrate_drift", "ShieldPreset", "PRESETS", "get_preset", "make_shield", "calibration_key",
    "LoopResult", "run_episodes", "calibrate_beta", "detection_rates", "LearnedShield", "load_learned_shield", "shield_sha256",
]
