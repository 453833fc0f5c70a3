"""Tests that read reference files from ``../shared`` fail, naming the path, where CI promises them; and no
test names an absolute path of one machine."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
#: A string that is an absolute path into some machine's file tree (not /proc, /dev or /tmp, which every
#: Linux has).
MACHINE_PATH = re.compile(r"^(/(work|home|Users|root|mnt|opt|srv|data|shared)\b|[A-Za-z]:\\)")


def test_a_missing_reference_file_fails_under_ci_naming_the_path(shared, tmp_path, monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(BaseException) as raised:  # a skip must not pass for this test's own skip
        shared("paper/gone.txt", root=tmp_path)
    assert raised.type is pytest.fail.Exception, raised
    assert re.search(r"reference file \.\./shared/paper/gone\.txt is missing \(.*gone\.txt\)", str(raised.value))
    (tmp_path / "paper").mkdir()
    (tmp_path / "paper" / "here.txt").write_text("x")
    assert shared("paper/here.txt", root=tmp_path).read_text() == "x"


def test_a_missing_reference_file_skips_outside_ci_naming_the_path(shared, tmp_path, monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(BaseException) as raised:
        shared("paper/gone.txt", root=tmp_path)
    assert raised.type is pytest.skip.Exception, raised
    assert "../shared/paper/gone.txt is not beside the repository" in str(raised.value)


def test_no_test_names_an_absolute_path_of_a_machine():
    found = []
    for path in sorted(TESTS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and MACHINE_PATH.match(node.value):
                if path.name == Path(__file__).name and node.value.startswith("^"):
                    continue
                found.append(f"{path.name}:{node.lineno}: {node.value!r}")
    assert not found, "tests name absolute paths (use paths relative to the repo, or the shared fixture): " + "; ".join(found)
