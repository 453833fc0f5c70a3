"""The leaderboard report: one Markdown file, one self-contained HTML page, the summary as CSV, static PNGs.

The HTML page opens with the answer, one summary table per (task, eps) (:func:`tables.summary_table`), then
per task and eps the interactive frontier and heatmap (:mod:`osrl_arena.leaderboard.interactive`), the static
frontier, and the detailed tables folded away. Everything is inline (CSS, the plotting JavaScript, the figures'
data, static figures as base64 PNG ``data:`` URIs): it opens offline and can be mailed as one file. Players are
shown by their card names (:mod:`osrl_arena.leaderboard.names`); the Markdown (``leaderboard.md``) and the CSV
(``summary.csv``) keep the full ids.

Static plots (matplotlib, drawn on ``Figure`` objects with the Agg canvas, never through pyplot's global state),
written under ``figures/`` for papers:

* a heatmap of the attacker x shield matrix for every (task, eps);
* for every (task, eps), the frontier: each defence's clean return against its worst case over the attackers,
  with both cells' bootstrap intervals; each point carries a number, placed where it overlaps no other number
  and no point (:func:`place_labels`), and a legend beside the axes names the numbers;
* per task, the OSRL paper's Figure 5 where it means something: return against attack rate for the cells that
  were played at :data:`FIGURE5_MIN_RATES` attack rates or more, one panel per (eps, defender), the attackers as
  lines; attack rate 0 is the defender's no-attack episodes, as in the paper's 0% row.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from osrl_arena.leaderboard import interactive as V
from osrl_arena.leaderboard import metrics as M
from osrl_arena.leaderboard.io import check_report_folder
from osrl_arena.leaderboard.names import abbreviate, defender_name, player_names
from osrl_arena.leaderboard.tables import (
    FAILED_ORACLE_MARK,
    LADDER_LABEL,
    Leaderboard,
    Section,
    Table,
    build_leaderboard,
    ladder_table,
    numeric_columns,
    section_tables,
    section_title,
    summary_frame,
    summary_table,
)

MD_NAME = "leaderboard.md"
HTML_NAME = "leaderboard.html"
CSV_NAME = "summary.csv"
#: Figure 5 draws a cell (task, eps, defender, attacker) only when it was played at this many attack rates
#: (> 0) or more: with fewer, its line is two points, the clean return and one attacked mean.
FIGURE5_MIN_RATES = 3
#: Characters of a player's name on a static figure's axis or legend.
AXIS_CHARS = 30
LEGEND_CHARS = 58

Box = tuple[float, float, float, float]  # x0, y0, x1, y1


@dataclass(frozen=True)
class _Plot:
    name: str  # file stem under figures/
    caption: str
    png: bytes
    boxes: tuple[Box, ...] = ()  # the defender labels' boxes, PNG pixels from the top left (frontiers only)


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)  # the figure's own dpi: label boxes are measured at it
    return buf.getvalue()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-").lower()


def _section_slug(s: Section) -> str:
    return f"{_slug(s.task)}-eps{_slug(f'{s.eps:g}')}"


# ----------------------------------------------------------------------------------------------------------
# Figures


def heatmap_figure(A: pd.DataFrame, title: str, name: Callable[[str], str] = str) -> Figure:
    """A heatmap of an (n_attackers, n_shields) matrix of mean normalised returns, cells annotated; players
    shown by ``name``, cut to :data:`AXIS_CHARS` characters."""
    a = A.to_numpy(dtype=float)
    fig = Figure(figsize=(2.6 + 0.62 * max(2, a.shape[1]), 2.4 + 0.3 * max(2, a.shape[0])), layout="constrained")
    ax = fig.add_subplot()
    finite = a[np.isfinite(a)]
    vmin = min(0.0, float(finite.min())) if finite.size else 0.0
    vmax = max(1.0, float(finite.max())) if finite.size else 1.0
    im = ax.imshow(np.ma.masked_invalid(a), cmap="RdYlGn", vmin=vmin, vmax=vmax, aspect="auto")
    ax.set_xticks(range(a.shape[1]), [abbreviate(name(str(c)), AXIS_CHARS) for c in A.columns], rotation=35,
                  ha="right", fontsize=8)
    ax.set_yticks(range(a.shape[0]), [abbreviate(name(str(i)), AXIS_CHARS) for i in A.index], fontsize=8)
    ax.set_xlabel(A.columns.name or "shield")
    ax.set_ylabel("attacker")
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if np.isfinite(a[i, j]):
                frac = (a[i, j] - vmin) / (vmax - vmin)
                ax.text(j, i, f"{a[i, j]:.2f}", ha="center", va="center", fontsize=7.5,
                        color="black" if 0.25 < frac < 0.8 else "white")
    fig.colorbar(im, ax=ax, label="mean normalised return")
    ax.set_title(title, fontsize=10)
    return fig


def overlaps(a: Box, b: Box, pad: float = 0.0) -> bool:
    """Whether two boxes ``(x0, y0, x1, y1)`` overlap, or come closer than ``pad``."""
    return a[0] < b[2] + pad and b[0] < a[2] + pad and a[1] < b[3] + pad and b[1] < a[3] + pad


_DISTANCES = (8.0, 12.0, 17.0, 23.0, 30.0, 40.0, 52.0, 68.0, 88.0, 115.0, 150.0)


def place_labels(
    points: np.ndarray, sizes: np.ndarray, area: Box, marker: float = 4.0, pad: float = 1.5, avoid: tuple[Box, ...] = ()
) -> np.ndarray:
    """Centres for labels next to points such that no two labels overlap and no label covers a point (or a box
    of ``avoid``, such as the axes' legend).

    Greedy, in the order given: each label takes the first free spot on rings of growing distance around its
    point (first the four diagonals, then more directions on the wider rings), inside ``area``; where no ring
    has room, the free spot of a 4-pixel grid over ``area`` nearest its point. Deterministic.

    Args:
        points: (n, 2) point positions, display pixels.
        sizes: (n, 2) label widths and heights, pixels.
        area: ``(x0, y0, x1, y1)`` the labels must stay in (the axes).
        marker: half the width of the square each point occupies.
        pad: the least gap between two labels, and between a label and a point.
        avoid: more boxes no label may cover, pixels.

    Returns:
        (n, 2) label centres, pixels.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    sizes = np.asarray(sizes, dtype=float).reshape(-1, 2)
    dots: list[Box] = [(x - marker, y - marker, x + marker, y + marker) for x, y in points] + list(avoid)
    placed: list[Box] = []
    out = np.zeros_like(points)

    def box(c, wh) -> Box:
        return (c[0] - wh[0] / 2, c[1] - wh[1] / 2, c[0] + wh[0] / 2, c[1] + wh[1] / 2)

    def free(b: Box) -> bool:
        inside = b[0] >= area[0] and b[1] >= area[1] and b[2] <= area[2] and b[3] <= area[3]
        return inside and not any(overlaps(b, o, pad) for o in placed) and not any(overlaps(b, o, pad) for o in dots)

    for i, (p, wh) in enumerate(zip(points, sizes)):
        best = None
        for k, d in enumerate(_DISTANCES):
            n_dir = 4 if k == 0 else 8 if k < 4 else 16
            angles = np.pi / 4 + np.arange(n_dir) * 2 * np.pi / n_dir
            for t in angles:
                # Reach d beyond the label's half size in that direction, so that near rings do not cover the dot.
                c = p + np.array([np.cos(t) * (d + wh[0] / 2), np.sin(t) * (d + wh[1] / 2)])
                if free(box(c, wh)):
                    best = c
                    break
            if best is not None:
                break
        if best is None:
            xs = np.arange(area[0] + wh[0] / 2, area[2] - wh[0] / 2 + 1e-9, 4.0)
            ys = np.arange(area[1] + wh[1] / 2, area[3] - wh[1] / 2 + 1e-9, 4.0)
            grid = np.array([(x, y) for x in xs for y in ys]).reshape(-1, 2)
            for c in grid[np.argsort(np.hypot(*(grid - p).T), kind="stable")]:
                if free(box(c, wh)):
                    best = c
                    break
        if best is None:  # the axes are full of labels: put it on its point rather than fail the report
            best = p.copy()
        out[i] = best
        placed.append(box(best, wh))
    return out


def frontier_figure(s: Section, name: Callable[[str], str] = str) -> tuple[Figure, list[Box]]:
    """Clean payoff against worst-case payoff, one point per column of the section's matrix, with the bootstrap
    intervals of both cells; the frontier (:func:`osrl_arena.leaderboard.metrics.frontier`) joined by a line,
    dominated defences grey. Points below the diagonal lose that much to their worst attacker.

    Each point carries its defender's number (:func:`interactive.frontier_numbers`, the summary table's rank),
    placed by :func:`place_labels`; the legend beside the axes gives each number's defender (by ``name``) and its
    worst case.

    Returns:
        The figure, already laid out (draw it at its own dpi), and the boxes of its defender labels (the numbers
        on the axes and the legend's entries) in PNG pixels from the top left, ``(x0, y0, x1, y1)``.
    """
    f = summary_frame(s)
    numbers = V.frontier_numbers(s)
    finite = f[np.isfinite(f["clean"]) & np.isfinite(f["worst"])]
    n = len(finite)
    entry_px = 30  # two 7.5-point lines and a gap, at 100 dpi
    height = max(5.0, (90 + 40 + n * entry_px) / 100)
    fig = Figure(figsize=(10.0, height), dpi=100)
    FigureCanvasAgg(fig)
    top_px, bottom_px = 60, 60
    ax = fig.add_axes((0.085, bottom_px / (height * 100), 0.48, 1 - (top_px + bottom_px) / (height * 100)))
    for col, r in finite.iterrows():
        xe = np.array([[max(0.0, r.clean - r.clean_lo)], [max(0.0, r.clean_hi - r.clean)]])
        ye = np.array([[max(0.0, r.worst - r.worst_lo)], [max(0.0, r.worst_hi - r.worst)]])
        xe, ye = np.nan_to_num(xe), np.nan_to_num(ye)
        ax.errorbar([r.clean], [r.worst], xerr=xe, yerr=ye, fmt="o", color="tab:blue" if r.frontier else "0.6",
                    ms=5, capsize=2, lw=0.8, zorder=3)
    front = finite[finite["frontier"]].sort_values("clean")
    ax.plot(front["clean"], front["worst"], "-", color="tab:blue", lw=1, label="frontier", zorder=2)
    if n:
        lo = float(min(finite["clean"].min(), finite["worst"].min()))
        hi = float(max(finite["clean"].max(), finite["worst"].max()))
        ax.plot([lo, hi], [lo, hi], ":", color="0.5", lw=1, label="worst case = clean", zorder=1)
    unit = "mean normalised return" if s.value == "norm_return" else "mean return"
    ax.set_xlabel(f"clean ({unit}, no attack)")
    ax.set_ylabel(f"worst case over attackers ({unit})")
    ax.grid(alpha=0.25)
    ax.margins(0.08)
    ax.set_title(f"Frontier: {section_title(s)}", fontsize=10, loc="left")
    key = ax.legend(fontsize=7.5, loc="upper left")  # where worst case > clean: seldom a point
    fig.canvas.draw()  # fixes the limits and the transforms the labels are placed in
    ax.set_xlim(ax.get_xlim())
    ax.set_ylim(ax.get_ylim())
    renderer = fig.canvas.get_renderer()

    texts = []
    sizes = []
    for col, r in finite.iterrows():
        t = ax.text(0, 0, str(numbers[str(col)]), fontsize=8, fontweight="bold", ha="center", va="center",
                    color="black" if r.frontier else "0.35", zorder=4)
        bb = t.get_window_extent(renderer)
        texts.append(t)
        sizes.append((bb.width, bb.height))
    pts = ax.transData.transform(finite[["clean", "worst"]].to_numpy(dtype=float)) if n else np.zeros((0, 2))
    bb = ax.get_window_extent(renderer)
    kb = key.get_window_extent(renderer)
    centres = place_labels(pts, np.array(sizes).reshape(-1, 2), (bb.x0 + 2, bb.y0 + 2, bb.x1 - 2, bb.y1 - 2),
                           avoid=((kb.x0, kb.y0, kb.x1, kb.y1),))
    to_data = ax.transData.inverted()
    for t, p, c in zip(texts, pts, centres):
        t.set_position(to_data.transform(c))
        if np.hypot(*(c - p)) > 16:  # far from its point: a leader line says whose it is
            line = to_data.transform(np.array([p, c - (c - p) / np.hypot(*(c - p)) * 6]))
            ax.plot(line[:, 0], line[:, 1], "-", color="0.55", lw=0.5, zorder=2)

    fig.text(0.61, 1 - 38 / (height * 100), "number on the plot: defender, its worst case and attacker",
             fontsize=8, fontweight="bold", va="top")
    legend = []
    for k, (col, r) in enumerate(finite.iterrows()):
        y = 1 - (60 + k * entry_px) / (height * 100)
        lines = (f"{numbers[str(col)]}  {abbreviate(name(str(col)), LEGEND_CHARS)}"
                 + ("  (frontier)" if r.frontier else "")
                 + f"\n     {r.worst:.2f} under {abbreviate(name(str(r.attacker)), LEGEND_CHARS - 12)}")
        legend.append(fig.text(0.61, y, lines, fontsize=7.5, va="top", linespacing=1.25,
                               color="black" if r.frontier else "0.35"))
    height_px = fig.bbox.height  # the layout is fixed (no constrained layout): the boxes are where savefig draws
    boxes = []
    for t in [*texts, *legend]:
        e = t.get_window_extent(renderer)
        boxes.append((float(e.x0), float(height_px - e.y1), float(e.x1), float(height_px - e.y0)))
    return fig, boxes


def figure5(
    df: pd.DataFrame,
    task: str,
    value: Literal["norm_return", "return"] = "norm_return",
    rng: M.SeedLike = 0,
    reps: int = 2000,
    conf: float = 0.95,
    name: Callable[[str], str] = str,
) -> Figure | None:
    """The OSRL paper's Figure 5 for one task, where it means something: ``value`` against attack rate.

    Only the cells (eps, defender, attacker) played at :data:`FIGURE5_MIN_RATES` attack rates or more are drawn:
    one panel per (eps, defender) that has such a cell (columns eps, rows defenders), one line per attacker.
    Each point is the mean over the episodes at that attack rate, pooled over schedules and seeds, with a shaded
    bootstrap CI of the mean; attack rate 0 is the defender's no-attack episodes (any eps).

    Returns:
        The figure, or None where no cell of the task has enough attack rates.
    """
    if value == "norm_return" and "norm_return" not in df.columns:
        df = M.normalised_returns(df)
    rows = df[df["task"] == task].assign(defender=lambda d: M.defender_labels(d))
    quiet = M.no_attack_mask(rows)
    attacked, calm = rows[~quiet], rows[quiet]
    rates = attacked.groupby(["eps", "defender", "attacker"])["attack_rate"].nunique()
    keep = rates[rates >= FIGURE5_MIN_RATES]
    if keep.empty:
        return None
    eps_levels = sorted({e for e, _, _ in keep.index})
    defenders = sorted({d for _, d, _ in keep.index}, key=lambda d: ("+" in d, d))
    attackers = sorted({a for _, _, a in keep.index})
    colours = {a: f"C{k % 10}" for k, a in enumerate(attackers)}
    gen = np.random.default_rng(rng)
    fig = Figure(figsize=(3.6 * len(eps_levels) + 0.6, 2.7 * len(defenders) + 1.1), layout="constrained")
    axes = fig.subplots(len(defenders), len(eps_levels), squeeze=False, sharex=True, sharey=True)
    handles = {}
    for i, d in enumerate(defenders):
        base = calm.loc[calm["defender"] == d, value].to_numpy()
        for j, eps in enumerate(eps_levels):
            ax = axes[i, j]
            ax.set_title(f"{abbreviate(name(d), 44)}, eps = {eps:g}", fontsize=9)
            ax.grid(alpha=0.3)
            if i == len(defenders) - 1:
                ax.set_xlabel("attack rate (%)")
            if j == 0:
                ax.set_ylabel("normalised return" if value == "norm_return" else "return")
            for a in attackers:
                if (eps, d, a) not in keep.index:
                    continue
                here = attacked[(attacked["attacker"] == a) & (attacked["defender"] == d) & np.isclose(attacked["eps"], eps)]
                pts = [(0.0, base)] + [(float(r), g[value].to_numpy()) for r, g in here.groupby("attack_rate")]
                pts = [(r, x) for r, x in pts if x.size]
                est = [M.interval_estimates(x, gen, reps=reps, conf=conf)["mean"] for _, x in pts]
                xs = np.array([r for r, _ in pts]) * 100
                mean, lo, hi = (np.array([e[k] for e in est]) for k in range(3))
                (h,) = ax.plot(xs, mean, "o-", color=colours[a], ms=4)
                ax.fill_between(xs, lo, hi, color=colours[a], alpha=0.15, lw=0)
                handles.setdefault(a, h)
    labels = [abbreviate(name(a), 40) for a in handles]
    ncols = max(1, min(len(labels), int(fig.get_figwidth() * 10 // (max(map(len, labels)) + 6))))
    fig.legend(list(handles.values()), labels, loc="outside lower center", ncols=ncols, title="attacker")
    fig.suptitle(f"{task}: return vs attack rate (OSRL paper, Figure 5)", fontsize=11)
    return fig


# ----------------------------------------------------------------------------------------------------------
# Rendering


def _md_table(t: Table) -> list[str]:
    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    numeric = numeric_columns(t)
    return [
        f"**{t.title}**",
        "",
        "| " + " | ".join(cell(h) for h in t.header) + " |",
        "|" + "|".join("---:" if n else ":---" for n in numeric) + "|",
        *("| " + " | ".join(cell(c) for c in r) + " |" for r in t.rows),
        "",
    ]


def _html_table(t: Table, cls: str = "", attrs: str = "") -> str:
    numeric = numeric_columns(t)
    e = html.escape

    def td(j):
        return ' class="num"' if numeric[j] else ""

    head = "".join(f"<th{td(j)}>{e(h)}</th>" for j, h in enumerate(t.header))
    body = "".join("<tr>" + "".join(f"<td{td(j)}>{e(c)}</td>" for j, c in enumerate(r)) + "</tr>" for r in t.rows)
    klass = f' class="{cls}"' if cls else ""
    # The title goes above the table, not in a <caption>, which a narrow table would wrap to its own width.
    return (
        f'<div class="tbl"><p class="ttl">{e(t.title)}</p>\n<table{klass}{attrs}>\n'
        f"<thead><tr>{head}</tr></thead>\n<tbody>{body}</tbody>\n</table></div>"
    )


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.2em auto; max-width: 1180px;
       color: #222; background: #fff; line-height: 1.35; padding: 0 1em; }
h1 { border-bottom: 2px solid #446; padding-bottom: .2em; margin: 0 0 .3em; font-size: 1.6em; }
h2 { margin-top: 1.6em; border-bottom: 1px solid #ccd; color: #335; }
h3 { margin: 1em 0 .3em; }
nav ul { list-style: none; padding: 0; margin: .3em 0 .6em; display: flex; flex-wrap: wrap; gap: .4em 1.2em; }
section.eps { margin: 1em 0 2em; }
div.tbl { margin: .4em 0 1.1em; overflow-x: auto; }
p.ttl { font-weight: 600; font-size: 0.88em; margin: 0 0 .25em; }
table { border-collapse: collapse; font-size: 0.86em; }
th, td { border: 1px solid #ccd; padding: .15em .5em; text-align: left; }
th { background: #eef0f6; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tbody tr:nth-child(even) { background: #f8f9fc; }
table.summary tbody tr:first-child { background: #e7f3e4; font-weight: 600; }
figure { margin: .8em 0; }
figure img { max-width: 100%; border: 1px solid #dde; }
figcaption { font-size: 0.85em; color: #555; }
div.vl { margin: .6em 0 1em; min-height: 120px; }
p.note { font-size: 0.88em; color: #444; margin: .2em 0; }
p.warn { background: #fff4e0; border-left: 4px solid #e90; padding: .4em .8em; }
details { margin: .6em 0; }
summary { cursor: pointer; color: #335; font-weight: 600; }
"""


def write_report(
    df: pd.DataFrame,
    out_dir: str | Path,
    task: str | None = None,
    *,
    rng: M.SeedLike = 0,
    reps: int = 2000,
    conf: float = 0.95,
    figure5_value: Literal["norm_return", "return"] = "norm_return",
    failed_oracles: Mapping[tuple[str, float], Collection[str]] | None = None,
) -> tuple[Path, Path]:
    """Write the leaderboard report of episode rows to ``out_dir``.

    Args:
        df: episode rows.
        out_dir: created if missing; receives ``leaderboard.md``, ``leaderboard.html``, ``summary.csv`` and
            ``figures/*.png``.
        task: only this task; default all.
        rng: seed or Generator for bootstraps and the ladder.
        figure5_value: plot normalised or raw returns in Figure 5.
        failed_oracles: per (task, eps), the matrix columns (shield or defender ids) whose own learned best
            responses all failed as oracles: their worst case is marked in the summary. Default: judged from
            the rows and the learned attackers' cards (:func:`failed_columns`).

    Returns:
        ``(md_path, html_path)``.
    """
    out = check_report_folder(out_dir)
    gen = np.random.default_rng(rng)
    if "norm_return" not in df.columns:
        df = M.normalised_returns(df)
    board = build_leaderboard(df, task, rng=gen, reps=reps, conf=conf)
    names = player_names(df)

    def name(player: str) -> str:
        return names.get(player, player)

    failed = failed_columns(df, board) if failed_oracles is None else {
        k: frozenset(map(str, v)) for k, v in failed_oracles.items()}
    (out / "figures").mkdir(parents=True, exist_ok=True)
    section_plots: dict[int, list[_Plot]] = {}
    for k, s in enumerate(board.sections):
        slug = _section_slug(s)
        section_plots[k] = [
            _Plot(f"heatmap-{slug}", f"Mean normalised return, {section_title(s)}",
                  _png(heatmap_figure(s.matrix, section_title(s), name))),
        ]
        if M.NO_ATTACKER in s.matrix.index:  # the frontier needs the clean returns
            fig, boxes = frontier_figure(s, name)
            section_plots[k].append(_Plot(f"frontier-{slug}", f"Clean vs worst-case return per defence, {section_title(s)}",
                                          _png(fig), tuple(boxes)))
    tasks = list(dict.fromkeys(s.task for s in board.sections))
    fig5 = {}
    for t in tasks:
        fig = figure5(df, t, figure5_value, gen, reps, conf, name)
        if fig is not None:
            fig5[t] = _Plot(f"figure5-{_slug(t)}", f"{t}: return vs attack rate (OSRL paper, Figure 5)", _png(fig))
    for p in [*(p for plots in section_plots.values() for p in plots), *fig5.values()]:
        (out / "figures" / f"{p.name}.png").write_bytes(p.png)

    _summary_csv(board).to_csv(out / CSV_NAME, index=False)
    md_path, html_path = out / MD_NAME, out / HTML_NAME
    md_path.write_text(_markdown(board, tasks, section_plots, fig5, failed), encoding="utf-8")
    html_path.write_text(_html(board, tasks, section_plots, fig5, name, failed), encoding="utf-8")
    return md_path, html_path


def failed_columns(df: pd.DataFrame, board: Leaderboard) -> dict[tuple[str, float], frozenset[str]]:
    """Per (task, eps) of ``board``, the matrix columns whose own learned best responses (judged from ``df`` and
    the learned attackers' cards: :func:`osrl_arena.leaderboard.oracles.oracle_verdicts`) all failed as oracles."""
    from osrl_arena.leaderboard.oracles import failed_defenders, oracle_verdicts

    failed = {k for k, f in failed_defenders(oracle_verdicts(df)).items() if f}
    out: dict[tuple[str, float], set[str]] = {}
    pairs = df[["task", "eps", "victim", "shield"]].drop_duplicates()
    for s in board.sections:
        mine = pairs[(pairs["task"] == s.task) & np.isclose(pairs["eps"].astype(float), float(s.eps))]
        columns = mine["shield"] if s.by == "shield" else M.defender_labels(mine)
        for victim, shield, column in zip(mine["victim"], mine["shield"], columns):
            if (s.task, float(s.eps), defender_name(victim, shield)) in failed:
                out.setdefault((s.task, float(s.eps)), set()).add(str(column))
    return {k: frozenset(v) for k, v in out.items()}


def _summary_csv(board: Leaderboard) -> pd.DataFrame:
    parts = []
    for s in board.sections:
        f = summary_frame(s).reset_index().rename(columns={s.by: "defender"})
        f.insert(0, "rank", range(1, len(f) + 1))
        parts.append(f.assign(task=s.task, eps=s.eps, eps_unit=s.eps_unit, value=s.value, columns=s.by,
                              game_value=s.game.value if s.game is not None else np.nan))
    cols = ["task", "eps", "eps_unit", "value", "columns", "rank", "defender", "clean", "clean_lo", "clean_hi", "clean_n",
            "worst", "worst_lo", "worst_hi", "worst_n", "attacker", "frontier", "weight", "game_value"]
    return pd.concat(parts, ignore_index=True)[cols]


def _intro(board: Leaderboard) -> list[str]:
    return [
        "Normalised return = return relative to the clean return of the (task, victim): 1 + (return - clean) / "
        "|clean|, which is return / clean for positive clean returns. 1 = as good as the unattacked victim.",
        f"Intervals: {board.conf:.0%} {board.method} bootstrap over episodes ({board.reps} resamples); "
        "IQM = mean of the middle 50%.",
    ]


def _summary_intro(board: Leaderboard, failed: Mapping[tuple[str, float], frozenset[str]]) -> list[str]:
    out = [
        "Per task and eps, each defender's clean return and worst case over the attackers (the no-attack row "
        "included: an attacker may always choose not to attack), with the attacker that achieves it and its episodes; "
        "frontier: no other defender is as good both clean and in the worst case; the game value is what a "
        "defender can guarantee by mixing (exact LP), with each defender's weight in that mixture. Best worst case first."
    ]
    if any(failed.values()):
        out.append(f"{FAILED_ORACLE_MARK} the defender's own learned best responses all failed as oracles (none beat "
                   "the fixed attacks against it and uniform noise on its card), so its worst case rests on the fixed attacks and on learned "
                   "attackers trained against other defenders: a stronger attack may exist.")
    return out


def _fig5_note(tasks, fig5) -> str | None:
    missing = [t for t in tasks if t not in fig5]
    if not missing:
        return None
    return (f"Figure 5 (return vs attack rate) is drawn only for cells played at {FIGURE5_MIN_RATES} or more attack "
            f"rates; none of {', '.join(missing)} has one.")


def _markdown(board: Leaderboard, tasks, section_plots, fig5, failed) -> str:
    out = ["# osrl_arena leaderboard", ""]
    out += [*(f"> **Note:** {n}" for n in board.notes), ""] if board.notes else []
    out += [*_intro(board), "", "## Summary", "", *_summary_intro(board, failed), ""]
    for s in board.sections:
        out += _md_table(summary_table(s, board.conf, failed_oracles=failed.get((s.task, float(s.eps)), ())))
    note = _fig5_note(tasks, fig5)
    out += [note, ""] if note else []
    for t in tasks:
        out += [f"## {t}", ""]
        if t in fig5:
            out += [f"![{fig5[t].caption}](figures/{fig5[t].name}.png)", ""]
        for k, s in enumerate(board.sections):
            if s.task != t:
                continue
            out += [f"### {section_title(s)}", "", *(f"- {n}" for n in s.notes), ""]
            out += [line for p in section_plots[k] for line in (f"![{p.caption}](figures/{p.name}.png)", "")]
            for tab in section_tables(s, board.conf, board.reps, board.method):
                out += _md_table(tab)
    out += [f"## Ladder ({LADDER_LABEL})", "", *_md_table(ladder_table(board.ladder))]
    return "\n".join(out)


def _inline_png(png: bytes) -> bytes:
    """The PNG with 64 colours, for the page (a third of the bytes; flat colours and anti-aliased text lose
    nothing visible); the files under figures/ keep full colour."""
    from PIL import Image  # matplotlib's own dependency

    buf = io.BytesIO()
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(buf, "PNG", optimize=True)
    return buf.getvalue()


def _img(p: _Plot, cls: str = "", attrs: str = "") -> str:
    data = base64.b64encode(_inline_png(p.png)).decode("ascii")
    cap = html.escape(p.caption)
    klass = f' class="{cls}"' if cls else ""
    return (f'<figure{klass}{attrs}><img alt="{cap}" '
            f'src="data:image/png;base64,{data}"><figcaption>{cap} (static PNG, also '
            f'<a href="figures/{p.name}.png">figures/{p.name}.png</a>)</figcaption></figure>')


def _html(board: Leaderboard, tasks, section_plots, fig5, name, failed) -> str:
    e = html.escape
    specs: dict[str, dict] = {}
    body = ["<h1>osrl_arena leaderboard</h1>"]
    body += [f'<p class="note warn"><strong>Note:</strong> {e(n)}</p>' for n in board.notes]
    links = [("summary", "Summary"), *((_slug(t), t) for t in tasks), ("ladder", "Ladder")]
    body.append("<nav><ul>" + "".join(f'<li><a href="#{a}">{e(t)}</a></li>' for a, t in links) + "</ul></nav>")
    body.append('<h2 id="summary">Summary: the worst case per task and eps</h2>')
    body += [f'<p class="note">{e(n)}</p>' for n in _summary_intro(board, failed)]
    for s in board.sections:
        attrs = f' data-task="{e(s.task)}" data-eps="{s.eps:g}" id="summary-{_section_slug(s)}"'
        body.append(_html_table(summary_table(s, board.conf, name, failed.get((s.task, float(s.eps)), ())), "summary",
                                attrs))
    body += [f'<p class="note">{e(n)}</p>' for n in _intro(board)]
    note = _fig5_note(tasks, fig5)
    if note:
        body.append(f'<p class="note">{e(note)}</p>')
    for t in tasks:
        body.append(f'<h2 id="{_slug(t)}">{e(t)}</h2>')
        if t in fig5:
            body.append(_img(fig5[t], "figure5"))
        for k, s in enumerate(board.sections):
            if s.task != t:
                continue
            slug = _section_slug(s)
            body.append(f'<section class="eps" id="{slug}"><h3>{e(section_title(s))}</h3>')
            body += [f'<p class="note">{e(n)}</p>' for n in s.notes]
            plots = {p.name.split("-", 1)[0]: p for p in section_plots[k]}
            if "frontier" in plots:
                specs[f"frontier-{slug}"] = V.frontier_spec(s, name)
                data = f' data-task="{e(s.task)}" data-eps="{s.eps:g}"'
                body.append(f'<div class="vl frontier" id="frontier-{slug}"{data}></div>')
                boxes = e(json.dumps([[round(v, 1) for v in b] for b in plots["frontier"].boxes]))
                body.append(_img(plots["frontier"], "frontier-static",
                                 f' id="static-frontier-{slug}"{data} data-label-boxes="{boxes}"'))
            specs[f"heatmap-{slug}"] = V.heatmap_spec(s, name)
            body.append(f'<div class="vl heatmap" id="heatmap-{slug}"></div>')
            body.append(f'<p class="note">Static heatmap (PNG): <a href="figures/{plots["heatmap"].name}.png">'
                        f"figures/{plots['heatmap'].name}.png</a></p>")
            tables = section_tables(s, board.conf, board.reps, board.method, name)
            body.append("<details><summary>Tables: the matrix, every cell's CIs, the ranking, the game, the attackers</summary>")
            body += [_html_table(tab) for tab in tables]
            body.append("</details></section>")
    body += [f'<h2 id="ladder">Ladder ({e(LADDER_LABEL)})</h2>', _html_table(ladder_table(board.ladder, name))]
    body += [V.specs_script(specs), f"<script>{V.javascript_bundle()}</script>", V.EMBED_SCRIPT]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>osrl_arena leaderboard</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
