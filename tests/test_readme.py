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
