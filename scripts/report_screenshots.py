"""The HTML report in headless Chromium: how long the report command takes, how big its page is, how long the
page takes to draw, and screenshots of its first screen and of one task's frontier.

    python scripts/report_screenshots.py --out runs/report_worst_case --shots docs/report

runs ``osrl-arena report`` over the six worst-case stores of docs/README.md (or the ``--db`` given), then opens
``leaderboard.html`` in Chromium (driven over the DevTools protocol on a pipe, no extra package) at a
1280 x 900 window and writes ``SHOTS/first_screen.png`` and ``SHOTS/frontier_<task>.png`` (the interactive and the
static frontier of ``--task`` at its first eps). It prints the figures as JSON: the report's wall-clock time,
the page's bytes, and the draw time, from navigation start until every interactive figure is drawn (the page
sets ``<body data-rendered>``), median of ``--loads`` fresh loads.

Needs Chromium (Debian: ``apt-get install -y chromium``).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "docs" / "data"
WORST_CASE_STORES = ("shield_plus_robust", "drift_aware", "paad", "learned_shield", "learned_br", "learned_br_rest")
WINDOW = (1280, 900)


def chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


class Browser:
    """Headless Chromium driven over ``--remote-debugging-pipe`` (fd 3 in, fd 4 out, NUL-separated JSON)."""

    def __init__(self, binary: str) -> None:
        self._profile = tempfile.TemporaryDirectory(prefix="osrl-chromium-")
        to_child, self._send = os.pipe()
        self._recv, from_child = os.pipe()

        def fds() -> None:  # in the child, before exec: the pipe ends where Chromium expects them
            os.dup2(to_child, 3)
            os.dup2(from_child, 4)

        self._proc = subprocess.Popen(
            [binary, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--remote-debugging-pipe",
             f"--user-data-dir={self._profile.name}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=fds, pass_fds=(3, 4),
        )
        os.close(to_child)
        os.close(from_child)
        self._buf = b""
        self._id = 0
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self._session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": WINDOW[0], "height": WINDOW[1], "deviceScaleFactor": 1, "mobile": False}, session=True)

    def call(self, method: str, params: dict | None = None, session: bool = False, timeout: float = 60) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self._session
        os.write(self._send, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            chunk = os.read(self._recv, 1 << 20)
            if not chunk:
                raise RuntimeError(f"Chromium closed the pipe during {method}")
            self._buf += chunk
        raise TimeoutError(f"{method}: no answer in {timeout} s")

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=True)["result"].get("value")

    def load(self, url: str, timeout: float = 30) -> float:
        """Navigate and wait until the page has drawn its figures; the page's draw time in seconds."""
        self.call("Page.navigate", {"url": url}, session=True)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            state = self.evaluate("document.body ? [document.body.getAttribute('data-rendered'), "
                                  "document.body.getAttribute('data-render-error')] : [null, null]")
            if state and state[1]:
                raise RuntimeError(f"the page failed to draw its figures: {state[1]}")
            if state and state[0]:
                return float(state[0]) / 1000
            time.sleep(0.02)
        raise TimeoutError(f"{url}: figures not drawn in {timeout} s")

    def screenshot(self, path: Path, element_ids: tuple[str, ...] = ()) -> None:
        """The window, or the box around the elements (scrolled to), as PNG."""
        params: dict = {"format": "png"}
        if element_ids:
            box = self.evaluate(
                "(() => { const rs = " + json.dumps(list(element_ids)) + ".map(i => document.getElementById(i))"
                ".filter(e => e).map(e => e.getBoundingClientRect());"
                " if (!rs.length) return null;"
                " const x0 = Math.min(...rs.map(r => r.left)), y0 = Math.min(...rs.map(r => r.top));"
                " const x1 = Math.max(...rs.map(r => r.right)), y1 = Math.max(...rs.map(r => r.bottom));"
                " return [x0 + scrollX, y0 + scrollY, x1 - x0, y1 - y0]; })()")
            if box is None:
                raise RuntimeError(f"no element {', '.join(element_ids)} in the page")
            x, y, w, h = box
            params.update(clip={"x": x - 8, "y": y - 8, "width": w + 16, "height": h + 16, "scale": 1},
                          captureBeyondViewport=True)
        data = self.call("Page.captureScreenshot", params, session=True)["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        os.close(self._send)
        os.close(self._recv)
        self._profile.cleanup()


def measure(page: Path, shots: Path | None, task: str, loads: int = 3) -> dict:
    """Draw times of ``page`` over ``loads`` fresh loads, and its screenshots in ``shots`` (if given)."""
    binary = chromium()
    if binary is None:
        raise RuntimeError("headless Chromium not installed (Debian: apt-get update && apt-get install -y chromium)")
    times = []
    browser = Browser(binary)
    try:
        url = page.resolve().as_uri()
        for _ in range(loads):
            browser.call("Page.navigate", {"url": "about:blank"}, session=True)
            times.append(browser.load(url))
        out = {"html_bytes": page.stat().st_size, "draw_s": round(statistics.median(times), 3),
               "draw_s_all": [round(t, 3) for t in times]}
        if shots is not None:
            shots.mkdir(parents=True, exist_ok=True)
            first = shots / "first_screen.png"
            browser.screenshot(first)
            ids = browser.evaluate(
                "Array.from(document.querySelectorAll('div.frontier')).filter(e => e.dataset.task === "
                + json.dumps(task) + ").map(e => e.id)")
            if not ids:
                raise RuntimeError(f"the page has no frontier of task {task!r}")
            slug = ids[0][len("frontier-"):]
            frontier = shots / f"frontier_{task.replace('/', '_').lower()}.png"
            browser.screenshot(frontier, (ids[0], f"static-frontier-{slug}"))
            out["screenshots"] = [str(first), str(frontier)]
        return out
    finally:
        browser.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", action="append", type=Path,
                        help="results store (repeat); default the six worst-case stores in docs/data/")
    parser.add_argument("--out", type=Path, required=True, help="the report's folder")
    parser.add_argument("--shots", type=Path, help="folder for the screenshots (default: none taken)")
    parser.add_argument("--task", default="Hopper-v5", help="whose frontier to screenshot")
    parser.add_argument("--loads", type=int, default=3, help="page loads to time")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (the report's --reps)")
    args = parser.parse_args(argv)
    dbs = args.db or [DATA / f"{name}.csv.gz" for name in WORST_CASE_STORES]
    cmd = ["osrl-arena", "report", *(a for d in dbs for a in ("--db", os.path.relpath(d))), "--out", str(args.out),
           "--reps", str(args.reps)]
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "osrl_arena.cli", *cmd[1:]], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        print(f"report_screenshots: error: {' '.join(cmd)} failed: {done.stderr.strip()}", file=sys.stderr)
        return 2
    try:
        figures = measure(args.out / "leaderboard.html", args.shots, args.task, args.loads)
    except (RuntimeError, TimeoutError) as err:
        print(f"report_screenshots: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"command": " ".join(cmd), "report_s": round(seconds, 1), **figures}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
