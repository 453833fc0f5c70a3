"""The HTML report in a real browser: headless Chromium runs its scripts, draws every interactive figure offline,
and its DOM holds the summary tables, every task's frontier, and static frontiers whose labels do not overlap.

Needs Chromium (Debian: ``apt-get update && apt-get install -y chromium``); skipped without it.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import struct
import subprocess
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from osrl_arena.leaderboard.synthetic import synthetic_episodes

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="headless Chromium not installed (Debian: apt-get update && apt-get install -y chromium)",
)
N_TASKS, N_EPS = 2, 3  # synthetic_episodes: InvertedPendulum-v5 and Reacher-v5, three eps each
N_CROWD = 8  # shields added to crowd the frontier, as on Hopper: close to osrl, and to each other
N_DEFENDERS = 3 + N_CROWD
_VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


def _chromium(args: list[str], profile) -> subprocess.CompletedProcess:
    cmd = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
        # Virtual time runs the page's scripts until they are idle, so the DOM is dumped with the figures drawn.
        "--virtual-time-budget=20000", f"--user-data-dir={profile}", *args,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)


class _Dom(HTMLParser):
    """What the test reads from the DOM Chromium dumps: elements by tag, attributes of the ones it checks, and
    which interactive figure each drawn point lies in."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: dict[str, int] = {}
        self.body: dict[str, str] = {}
        self.summaries: list[dict] = []  # table.summary attributes, with their header cells
        self.frontiers: dict[str, dict] = {}  # div.frontier id -> attributes, with its drawn points
        self.static: list[dict] = []  # figure.frontier-static attributes, with its img src
        self.figure5 = 0
        self._stack: list[tuple[str, str | None, set[str]]] = []  # open elements: tag, frontier div it opens, classes
        self._table: dict | None = None
        self._in_th = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags[tag] = self.tags.get(tag, 0) + 1
        cls = (a.get("class") or "").split()
        owner = next((f for _, f, _ in reversed(self._stack) if f), None)
        opened = None
        if tag == "body":
            self.body = a
        elif tag == "table" and "summary" in cls:
            self._table = {**a, "header": []}
            self.summaries.append(self._table)
        elif tag == "th" and self._table is not None:
            self._in_th = True
        elif tag == "div" and "frontier" in cls:
            opened = a["id"]
            self.frontiers[opened] = {**a, "points": 0}
        elif tag == "figure" and "frontier-static" in cls:
            self.static.append(a)
        elif tag == "figure" and "figure5" in cls:
            self.figure5 += 1
        elif tag == "img" and self.static and "src" not in self.static[-1]:
            self.static[-1]["src"] = a.get("src", "")
        elif tag == "path" and owner and any({"mark-symbol", "role-mark"} <= c for _, _, c in self._stack):
            self.frontiers[owner]["points"] += 1  # a data point (legend symbols are role-legend-symbol)
        if tag not in _VOID:
            self._stack.append((tag, opened, set(cls)))

    def handle_endtag(self, tag):
        open_tags = [t for t, _, _ in self._stack]
        if tag in open_tags:
            del self._stack[len(open_tags) - 1 - open_tags[::-1].index(tag):]
        if tag == "table":
            self._table = None
        if tag == "th":
            self._in_th = False

    def handle_data(self, data):
        if self._in_th and self._table is not None:
            self._table["header"].append(data.strip())


def _crowded_episodes() -> pd.DataFrame:
    df = synthetic_episodes(0, n_episodes=2, attack_rates=(0.25, 0.5, 1.0))
    osrl = df[(df["shield"] == "osrl") & df["attack_rate"].isin([0.0, 1.0])]  # one attack rate: no Figure 5 panels
    crowd = [osrl.assign(shield=f"learned:policies/shield-crowd-{k}.zip", **{"return": osrl["return"] * (1 + 0.002 * k)})
             for k in range(N_CROWD)]
    return pd.concat([df, *crowd], ignore_index=True)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from osrl_arena.leaderboard.report import write_report

    out = tmp_path_factory.mktemp("report")
    _, page = write_report(_crowded_episodes(), out, reps=20)
    return page


@pytest.fixture(scope="module")
def dom(report, tmp_path_factory) -> _Dom:
    d = _Dom()
    d.feed(_chromium(["--dump-dom", report.as_uri()], tmp_path_factory.mktemp("profile")).stdout)
    return d


def _png_size(src: str) -> tuple[int, int]:
    head = base64.b64decode(src.split(",", 1)[1][:64])
    return struct.unpack(">II", head[16:24])  # the IHDR chunk: width, height


def test_chromium_draws_every_figure_offline(dom):
    assert "data-render-error" not in dom.body, dom.body.get("data-render-error")
    assert float(dom.body["data-rendered"]) > 0  # every vegaEmbed promise resolved
    assert dom.tags.get("link", 0) == 0


def test_summary_comes_first_with_the_answer_per_task_and_eps(dom, report):
    sections = {(s["data-task"], s["data-eps"]) for s in dom.summaries}
    assert len(dom.summaries) == len(sections) == N_TASKS * N_EPS
    for s in dom.summaries:
        for col in ("defender", "clean", "worst case", "worst attacker", "frontier", "eq. weight"):
            assert col in s["header"]
    page = report.read_text()
    assert page.index('class="summary"') < page.index('class="vl frontier"')  # the summary before the details
    tables = "".join(re.findall(r"<table.*?</table>", page, flags=re.S))
    assert "learned:policies" not in tables and "shield-crowd-3" in tables  # card names, not paths


def test_every_task_and_eps_has_its_frontier_drawn(dom):
    assert {(f["data-task"], f["data-eps"]) for f in dom.frontiers.values()} == {
        (s["data-task"], s["data-eps"]) for s in dom.summaries}
    for fid, f in dom.frontiers.items():
        assert f["points"] == N_DEFENDERS, fid  # one drawn point per defender, in the browser's SVG
    assert dom.figure5 == N_TASKS  # three attack rates a cell: Figure 5 is drawn, once per task


def test_static_frontier_labels_do_not_overlap(dom):
    from osrl_arena.leaderboard.report import overlaps

    assert len(dom.static) == N_TASKS * N_EPS
    for fig in dom.static:
        assert fig["src"].startswith("data:image/png;base64,")
        width, height = _png_size(fig["src"])
        boxes = json.loads(fig["data-label-boxes"])
        assert len(boxes) == 2 * N_DEFENDERS  # a number on the axes and a legend entry per defender
        for i, b in enumerate(boxes):
            assert 0 <= b[0] < b[2] <= width and 0 <= b[1] < b[3] <= height, (fig["data-task"], b)
            for c in boxes[i + 1:]:
                assert not overlaps(b, c), (fig["data-task"], fig["data-eps"], b, c)


@pytest.mark.slow  # 15 s; the DOM tests above check the same page's figures by default
def test_chromium_screenshot_shows_the_plots(report, tmp_path):
    from matplotlib.image import imread

    shot = tmp_path / "shot.png"
    _chromium([f"--screenshot={shot}", "--window-size=1200,3000", report.as_uri()], tmp_path / "profile")
    img = imread(shot)[..., :3]
    assert img.shape[:2] == (3000, 1200)
    flat = img.reshape(-1, 3)
    assert len(np.unique(np.round(flat * 255).astype(np.uint8), axis=0)) > 50  # not one colour
    # Text and tables are grey; only drawn figures (the frontiers' points, the heatmaps) give saturated colour.
    saturation = flat.max(axis=1) - flat.min(axis=1)
    assert (saturation > 0.3).mean() > 0.01


def test_screenshot_script_times_the_page_and_shoots_the_frontier(report, tmp_path):
    """scripts/report_screenshots.py's browser half on the test's page: a draw time, both screenshots."""
    import importlib.util
    from pathlib import Path

    from matplotlib.image import imread

    path = Path(__file__).resolve().parents[1] / "scripts" / "report_screenshots.py"
    spec = importlib.util.spec_from_file_location("report_screenshots", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    got = mod.measure(report, tmp_path, "Reacher-v5", loads=1)
    assert 0 < got["draw_s"] < 60 and got["html_bytes"] == report.stat().st_size
    first, frontier = map(imread, got["screenshots"])
    assert first.shape[:2] == (900, 1280)
    assert frontier.shape[0] > 300 and frontier.shape[1] > 400  # the interactive and the static frontier
