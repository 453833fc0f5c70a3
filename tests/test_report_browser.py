"""The HTML report in a real browser: headless Chromium parses it, and its screenshot shows the plots.

Needs Chromium (Debian: ``apt-get update && apt-get install -y chromium``); skipped without it.
"""

from __future__ import annotations

import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest

from osrl_arena.leaderboard.synthetic import synthetic_episodes

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="headless Chromium not installed (Debian: apt-get update && apt-get install -y chromium)",
)
N_TASKS, N_EPS = 2, 3  # synthetic_episodes: InvertedPendulum-v5 and Reacher-v5, three eps each


def _chromium(args: list[str], profile) -> subprocess.CompletedProcess:
    cmd = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
        f"--user-data-dir={profile}", *args,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90, check=True)


class _Dom(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: dict[str, int] = {}
        self.img_src: list[str] = []
        self.titles: list[str] = []  # table titles, <p class="ttl">
        self._in_title = False

    def handle_starttag(self, tag, attrs):
        self.tags[tag] = self.tags.get(tag, 0) + 1
        if tag == "img":
            self.img_src.append(dict(attrs).get("src", ""))
        self._in_title = tag == "p" and dict(attrs).get("class") == "ttl"

    def handle_data(self, data):
        if self._in_title:
            self.titles.append(data)
            self._in_title = False


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from osrl_arena.leaderboard.report import write_report

    out = tmp_path_factory.mktemp("report")
    _, page = write_report(synthetic_episodes(0, n_episodes=2, attack_rates=(0.5, 1.0)), out, reps=100)
    return page


def test_chromium_parses_tables_and_inline_images(report, tmp_path):
    dom = _Dom()
    dom.feed(_chromium(["--dump-dom", report.as_uri()], tmp_path / "profile").stdout)
    sections = N_TASKS * N_EPS
    assert dom.tags.get("table") == sections * 5 + 1  # 5 tables per (task, eps), then the ladder
    assert dom.tags.get("img") == 2 * sections + N_TASKS  # heatmaps and frontiers + Figure 5s
    assert all(src.startswith("data:image/png;base64,") for src in dom.img_src)
    assert dom.tags.get("script", 0) == 0 and dom.tags.get("link", 0) == 0
    assert len(dom.titles) == dom.tags["table"]  # every table has its title above it
    assert any("mixes attackers and shields on one scale" in c for c in dom.titles)
    assert sum("Zero-sum game" in c for c in dom.titles) == sections


@pytest.mark.slow  # 15 s; the DOM test above checks the same page's inline images by default
def test_chromium_screenshot_shows_the_plots(report, tmp_path):
    from matplotlib.image import imread

    shot = tmp_path / "shot.png"
    _chromium([f"--screenshot={shot}", "--window-size=1200,2000", report.as_uri()], tmp_path / "profile")
    img = imread(shot)[..., :3]
    assert img.shape[:2] == (2000, 1200)
    flat = img.reshape(-1, 3)
    assert len(np.unique(np.round(flat * 255).astype(np.uint8), axis=0)) > 50  # not one colour
    # Text and tables are grey; only decoded plots (Figure 5's lines, the heatmap) give saturated colour.
    saturation = flat.max(axis=1) - flat.min(axis=1)
    assert (saturation > 0.3).mean() > 0.01
