"""The README's code runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_attacker_example_runs_and_is_short(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    example = next(b for b in blocks if "class PushAway" in b)
    code_lines = [l for l in example.splitlines() if l.strip()]
    assert len(code_lines) < 30
    exec(compile(example, "README.md", "exec"), {"__name__": "readme"})
    ret, attacked, detections = capsys.readouterr().out.split()
    assert int(attacked) > 0 and float(ret) < 1000  # it attacks, and at eps 0.3 it topples the pendulum


def test_readme_is_a_short_users_document():
    assert len(README.read_text().splitlines()) <= 250


def test_readme_tournament_example_is_a_valid_config():
    import tomllib

    from osrl_arena.tournament.config import parse

    block = next(b for b in re.findall(r"```toml\n(.*?)```", README.read_text(), flags=re.S) if "[[block]]" in b)
    tournament = parse(tomllib.loads(block), source="README.md")
    assert tournament.cells  # validated whole, artifacts loaded


def test_readme_tables_name_every_attacker_shield_and_victim():
    import json

    from osrl_arena.attacks.registry import ATTACKER_NAMES
    from osrl_arena.shields.presets import PRESETS

    text = README.read_text()
    named = set(re.findall(r"`([^`\s]+)`", text))
    assert {a for a in ATTACKER_NAMES if not a.startswith("learned:")} <= named and "learned:<zip>" in named
    assert {p.name for p in PRESETS.values()} <= named
    policies = Path(__file__).resolve().parents[1] / "policies"
    for card in policies.glob("*.json"):
        if card.name.startswith(("dyn-", "attacker-")):
            continue
        name = json.loads(card.read_text())["name"]
        if name.startswith("zhang2020-"):  # the released agents, by kind and task suffix
            kind, suffix = name.rsplit("-", 1)
            assert f"{kind}-*" in named and f"-{suffix}" in named, name
        elif name.startswith("br-"):  # one best response per defence, by pattern (docs/results.md lists each)
            assert "br-*" in named, name
        elif name.startswith("liang2022-wocar-ppo-"):  # WocaR-PPO's released agents (docs/wocar_victims.md lists each)
            assert "liang2022-wocar-ppo-*" in named, name
        else:
            assert name in named, name
