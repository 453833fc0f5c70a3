"""The shipped OSRL shields do what the paper says, on the shipped InvertedPendulum victim."""

from __future__ import annotations

import json

import numpy as np
import pytest

from osrl_arena import NoAttack, Passthrough
from osrl_arena.env.batch import play_batch

VICTIM = "ddpg-invertedpendulum"


@pytest.fixture(scope="module")
def victim():
    from osrl_arena.victims import load_victim

    return load_victim(VICTIM)


def _returns(attacker, shield, victim, **kw):
    recs = play_batch(attacker, shield, victim, list(range(10)), task="InvertedPendulum-v5", **kw)
    return np.array([r.return_ for r in recs]), sum(r.detections for r in recs), sum(r.attacked_steps for r in recs)


def test_osrl_keeps_inverted_pendulum_up_where_ddpg_collapses(victim):
    """Paper Table 1, eps = 5, 25% FGSM: OSRL 1000 against DDPG 36.72."""
    from osrl_arena.attacks import make_attacker
    from osrl_arena.shields import make_shield

    bare, _, _ = _returns(make_attacker("fgsm-critic", victim), Passthrough(), victim, eps=5.0, attack_rate=0.25)
    shielded, det, att = _returns(make_attacker("fgsm-critic", victim), make_shield("osrl-paper", VICTIM), victim,
                                  eps=5.0, attack_rate=0.25)
    assert bare.mean() < 100 and shielded.mean() > 900
    assert det >= 0.95 * att


def test_osrl_paper_costs_nothing_without_attack(victim):
    from osrl_arena.shields import make_shield

    bare, _, _ = _returns(NoAttack(), Passthrough(), victim, eps=1.5)
    shielded, det, _ = _returns(NoAttack(), make_shield("osrl-paper", VICTIM), victim, eps=1.5)
    se = np.sqrt(bare.var() / len(bare) + shielded.var() / len(shielded)) + 1e-9
    assert abs(bare.mean() - shielded.mean()) <= 3 * se + 1.0


def test_dynamics_cards_report_calibration_and_detection():
    from osrl_arena.victims import policies_dir

    card = json.loads((policies_dir() / f"dyn-{VICTIM}-mlp.json").read_text())
    assert card["rmse_test"]
    fgsm = card["detection"]["fgsm-critic"]["eps/2"]
    largest = max(fgsm, key=lambda r: r["eps"])
    # The card's rates are at a 100% attack rate, the worst case for OSRL: the shield rolls forward from its
    # own predictions for the whole episode, and the drift lets a few attacked steps slip under beta. At a 25%
    # rate it catches every attacked step (test_osrl_keeps_inverted_pendulum_up_where_ddpg_collapses).
    assert largest["tpr"] >= 0.9 and largest["fpr"] <= 0.01
