"""The leaderboard report: one Markdown file and one self-contained HTML page.

The HTML page carries everything inline (CSS in a ``<style>``, plots as base64 PNG ``data:`` URIs, no
external URL), so it can be mailed or attached to a CI run as one file. The Markdown file shows the same
tables and links the same plots, written as PNG files under ``figures/`` next to it.

Plots (matplotlib, drawn on ``Figure`` objects with the Agg canvas, never through pyplot's global state):

* a heatmap of the attacker x shield matrix for every (task, eps);
* for every (task, eps), the frontier: each defence's clean return against its worst case over the
  attackers, with both cells' bootstrap intervals;
* per task, the OSRL paper's Figure 5: return (normalised, or raw) against attack rate, one panel per eps
  (columns) and attacker (rows), one line per defender (victim+shield, e.g. ``ddpg``, ``sa-ddpg``,
  ``ddpg+osrl``); attack rate 0 is the defender's no-attack episodes, as in the paper's 0% row.
"""

from __future__ import annotations

import base64
import html
import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard import metrics as M
from osrl_arena.leaderboard.io import check_report_folder
from osrl_arena.leaderboard.tables import (
    LADDER_LABEL,
    Leaderboard,
    Section,
    Table,
    build_leaderboard,
    ladder_table,
    numeric_columns,
    section_tables,
    section_title,
)

MD_NAME = "leaderboard.md"
HTML_NAME = "leaderboard.html"


@dataclass(frozen=True)
class _Plot:
    name: str  # file stem under figures/
    caption: str
    png: bytes


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-").lower()


# ----------------------------------------------------------------------------------------------------------
# Figures


def heatmap_figure(A: pd.DataFrame, title: str) -> Figure:
    """A heatmap of an (n_attackers, n_shields) matrix of mean normalised returns, cells annotated."""
    a = A.to_numpy(dtype=float)
    fig = Figure(figsize=(1.6 + 1.1 * max(2, a.shape[1]), 1.4 + 0.5 * max(2, a.shape[0])), layout="constrained")
    ax = fig.add_subplot()
    finite = a[np.isfinite(a)]
    vmin = min(0.0, float(finite.min())) if finite.size else 0.0
    vmax = max(1.0, float(finite.max())) if finite.size else 1.0
    im = ax.imshow(np.ma.masked_invalid(a), cmap="RdYlGn", vmin=vmin, vmax=vmax, aspect="auto")
    ax.set_xticks(range(a.shape[1]), [str(c) for c in A.columns], rotation=30, ha="right")
    ax.set_yticks(range(a.shape[0]), [str(i) for i in A.index])
    ax.set_xlabel(A.columns.name or "shield")
    ax.set_ylabel("attacker")
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if np.isfinite(a[i, j]):
                frac = (a[i, j] - vmin) / (vmax - vmin)
                ax.text(j, i, f"{a[i, j]:.2f}", ha="center", va="center", fontsize=9, color="black" if 0.25 < frac < 0.8 else "white")
    fig.colorbar(im, ax=ax, label="mean normalised return")
    ax.set_title(title, fontsize=10)
    return fig


def frontier_figure(s: Section) -> Figure:
    """Clean payoff against worst-case payoff, one point per column of the section's matrix, with the
    bootstrap intervals of both cells; the frontier (:func:`osrl_arena.leaderboard.metrics.frontier`) joined
    by a line, dominated defences grey. Points below the diagonal lose that much to their worst attacker."""
    f = M.frontier(s.matrix)
    iv = s.intervals.set_index(["row", "col"])

    def err(row: str, col: str, mid: float) -> tuple[float, float]:
        if (row, col) not in iv.index or not np.isfinite(mid):
            return 0.0, 0.0
        r = iv.loc[(row, col)]
        return max(0.0, mid - float(r["mean_lo"])), max(0.0, float(r["mean_hi"]) - mid)

    fig = Figure(figsize=(7.2, 5.0), layout="constrained")
    ax = fig.add_subplot()
    finite = f[np.isfinite(f["clean"]) & np.isfinite(f["worst"])]
    for name, r in finite.iterrows():
        xe = np.array(err(M.NO_ATTACKER, name, r.clean)).reshape(2, 1)
        ye = np.array(err(r.attacker, name, r.worst)).reshape(2, 1)
        colour = "tab:blue" if r.frontier else "0.6"
        ax.errorbar([r.clean], [r.worst], xerr=xe, yerr=ye, fmt="o", color=colour, ms=5, capsize=2)
        ax.annotate(f"{name}\n({r.attacker})", (r.clean, r.worst), textcoords="offset points", xytext=(5, 4),
                    fontsize=7, color="black" if r.frontier else "0.45")
    front = finite[finite["frontier"]].sort_values("clean")
    ax.plot(front["clean"], front["worst"], "-", color="tab:blue", lw=1, label="frontier")
    if not finite.empty:
        lo = float(min(finite["clean"].min(), finite["worst"].min()))
        hi = float(max(finite["clean"].max(), finite["worst"].max()))
        ax.plot([lo, hi], [lo, hi], ":", color="0.5", lw=1, label="worst case = clean")
    unit = "mean normalised return" if s.value == "norm_return" else "mean return"
    ax.set_xlabel(f"clean ({unit}, no attack)")
    ax.set_ylabel(f"worst case over attackers ({unit})")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"Frontier: {section_title(s)}", fontsize=10)
    return fig


def figure5(
    df: pd.DataFrame,
    task: str,
    value: Literal["norm_return", "return"] = "norm_return",
    rng: M.SeedLike = 0,
    reps: int = 2000,
    conf: float = 0.95,
) -> Figure:
    """The OSRL paper's Figure 5 for one task: ``value`` against attack rate, one line per defender.

    Panels: one column per eps, one row per attacker. Each point is the mean over the defender's episodes at
    that (attacker, eps, attack rate), pooled over schedules and seeds, with a shaded bootstrap CI of the
    mean; attack rate 0 is the defender's no-attack episodes (any eps).
    """
    if value == "norm_return" and "norm_return" not in df.columns:
        df = M.normalised_returns(df)
    rows = df[df["task"] == task].assign(defender=lambda d: M.defender_labels(d))
    quiet = M.no_attack_mask(rows)
    attacked, calm = rows[~quiet], rows[quiet]
    attackers = sorted(set(attacked["attacker"]))
    eps_levels = sorted(set(attacked["eps"]))
    if not attackers:
        raise ArenaError(f"task {task!r} has no attack episodes to plot")
    defenders = sorted(set(rows["defender"]), key=lambda d: ("+" in d, d))
    gen = np.random.default_rng(rng)
    fig = Figure(figsize=(3.6 * len(eps_levels) + 0.6, 2.8 * len(attackers) + 0.9), layout="constrained")
    axes = fig.subplots(len(attackers), len(eps_levels), squeeze=False, sharex=True, sharey=True)
    colours = {d: f"C{k % 10}" for k, d in enumerate(defenders)}
    for i, attacker in enumerate(attackers):
        for j, eps in enumerate(eps_levels):
            ax = axes[i, j]
            here = attacked[(attacked["attacker"] == attacker) & np.isclose(attacked["eps"], eps)]
            for d in defenders:
                pts = [(0.0, calm.loc[calm["defender"] == d, value].to_numpy())]
                pts += [(float(r), g[value].to_numpy()) for r, g in here[here["defender"] == d].groupby("attack_rate")]
                pts = [(r, x) for r, x in pts if x.size]
                if not any(r > 0 for r, _ in pts):
                    continue
                est = [M.interval_estimates(x, gen, reps=reps, conf=conf)["mean"] for _, x in pts]
                xs = np.array([r for r, _ in pts]) * 100
                mean, lo, hi = (np.array([e[k] for e in est]) for k in range(3))
                ax.plot(xs, mean, "o-", color=colours[d], label=d, ms=4)
                ax.fill_between(xs, lo, hi, color=colours[d], alpha=0.15, lw=0)
            ax.set_title(f"{attacker}, eps = {eps:g}", fontsize=10)
            ax.grid(alpha=0.3)
            if i == len(attackers) - 1:
                ax.set_xlabel("attack rate (%)")
            if j == 0:
                ax.set_ylabel("normalised return" if value == "norm_return" else "return")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    for ax in axes.flat:  # a defender missing from the first panel still gets a legend entry
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    # As many columns as the labels fit across the figure (about 10 characters an inch at this font size):
    # long victim+shield labels in six columns would run off both edges.
    per_col = max((len(lab) for lab in labels), default=1) + 6
    ncols = max(1, min(len(labels), 6, int(fig.get_figwidth() * 10 // per_col)))
    fig.legend(handles, labels, loc="outside lower center", ncols=ncols, title="defender (victim+shield)")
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


def _html_table(t: Table) -> str:
    numeric = numeric_columns(t)
    e = html.escape

    def cls(j):
        return ' class="num"' if numeric[j] else ""

    head = "".join(f"<th{cls(j)}>{e(h)}</th>" for j, h in enumerate(t.header))
    body = "".join("<tr>" + "".join(f"<td{cls(j)}>{e(c)}</td>" for j, c in enumerate(r)) + "</tr>" for r in t.rows)
    # The title goes above the table, not in a <caption>, which a narrow table would wrap to its own width.
    return (
        f'<div class="tbl"><p class="ttl">{e(t.title)}</p>\n<table>\n<thead><tr>{head}</tr></thead>\n'
        f"<tbody>{body}</tbody>\n</table></div>"
    )


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 1150px;
       color: #222; background: #fff; line-height: 1.4; padding: 0 1em; }
h1 { border-bottom: 2px solid #446; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #ccd; color: #335; }
section.eps { margin: 1.2em 0 2em; }
div.tbl { margin: .6em 0 1.4em; }
p.ttl { font-weight: 600; font-size: 0.9em; margin: 0 0 .3em; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccd; padding: .2em .6em; text-align: left; }
th { background: #eef0f6; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
tbody tr:nth-child(even) { background: #f8f9fc; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #dde; }
figcaption { font-size: 0.85em; color: #555; }
p.note { font-size: 0.9em; color: #444; margin: .2em 0; }
p.warn { background: #fff4e0; border-left: 4px solid #e90; padding: .4em .8em; }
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
) -> tuple[Path, Path]:
    """Write the leaderboard report of episode rows to ``out_dir``.

    Args:
        df: episode rows.
        out_dir: created if missing; receives ``leaderboard.md``, ``leaderboard.html`` and ``figures/*.png``.
        task: only this task; default all.
        rng: seed or Generator for bootstraps and the ladder.
        figure5_value: plot normalised or raw returns in Figure 5.

    Returns:
        ``(md_path, html_path)``.
    """
    out = check_report_folder(out_dir)
    gen = np.random.default_rng(rng)
    if "norm_return" not in df.columns:
        df = M.normalised_returns(df)
    board = build_leaderboard(df, task, rng=gen, reps=reps, conf=conf)
    (out / "figures").mkdir(parents=True, exist_ok=True)

    section_plots: dict[int, list[_Plot]] = {}
    for k, s in enumerate(board.sections):
        slug = f"{_slug(s.task)}-eps{_slug(f'{s.eps:g}')}"
        section_plots[k] = [
            _Plot(f"heatmap-{slug}", f"Mean normalised return, {section_title(s)}", _png(heatmap_figure(s.matrix, section_title(s)))),
        ]
        if M.NO_ATTACKER in s.matrix.index:  # the frontier needs the clean returns
            section_plots[k].append(
                _Plot(f"frontier-{slug}", f"Clean vs worst-case return per defence, {section_title(s)}", _png(frontier_figure(s)))
            )
    tasks = list(dict.fromkeys(s.task for s in board.sections))
    fig5 = {
        t: _Plot(f"figure5-{_slug(t)}", f"{t}: return vs attack rate per defender (OSRL paper, Figure 5)", _png(figure5(df, t, figure5_value, gen, reps, conf)))
        for t in tasks
    }
    for p in [*(p for plots in section_plots.values() for p in plots), *fig5.values()]:
        (out / "figures" / f"{p.name}.png").write_bytes(p.png)

    md_path, html_path = out / MD_NAME, out / HTML_NAME
    md_path.write_text(_markdown(board, tasks, section_plots, fig5), encoding="utf-8")
    html_path.write_text(_html(board, tasks, section_plots, fig5), encoding="utf-8")
    return md_path, html_path


def _intro(board: Leaderboard) -> list[str]:
    return [
        "Normalised return = return relative to the clean return of the (task, victim): 1 + (return - clean) / "
        "|clean|, which is return / clean for positive clean returns. 1 = as good as the unattacked victim.",
        f"Intervals: {board.conf:.0%} {board.method} bootstrap over episodes ({board.reps} resamples); "
        "IQM = mean of the middle 50%.",
    ]


def _markdown(board: Leaderboard, tasks, section_plots, fig5) -> str:
    out = ["# osrl_arena leaderboard", ""]
    out += [*(f"> **Note:** {n}" for n in board.notes), ""] if board.notes else []
    out += [*_intro(board), ""]
    for t in tasks:
        out += [f"## {t}", "", f"![{fig5[t].caption}](figures/{fig5[t].name}.png)", ""]
        for k, s in enumerate(board.sections):
            if s.task != t:
                continue
            out += [f"### {section_title(s)}", "", *(f"- {n}" for n in s.notes), ""]
            out += [line for p in section_plots[k] for line in (f"![{p.caption}](figures/{p.name}.png)", "")]
            for tab in section_tables(s, board.conf, board.reps, board.method):
                out += _md_table(tab)
    out += [f"## Ladder ({LADDER_LABEL})", "", *_md_table(ladder_table(board.ladder))]
    return "\n".join(out)


def _img(p: _Plot) -> str:
    data = base64.b64encode(p.png).decode("ascii")
    cap = html.escape(p.caption)
    return f'<figure><img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>'


def _html(board: Leaderboard, tasks, section_plots, fig5) -> str:
    e = html.escape
    body = ["<h1>osrl_arena leaderboard</h1>"]
    body += [f'<p class="note warn"><strong>Note:</strong> {e(n)}</p>' for n in board.notes]
    body += [f'<p class="note">{e(n)}</p>' for n in _intro(board)]
    body.append("<nav><ul>" + "".join(f'<li><a href="#{_slug(t)}">{e(t)}</a></li>' for t in tasks) + '<li><a href="#ladder">Ladder</a></li></ul></nav>')
    for t in tasks:
        body += [f'<h2 id="{_slug(t)}">{e(t)}</h2>', _img(fig5[t])]
        for k, s in enumerate(board.sections):
            if s.task != t:
                continue
            body.append(f'<section class="eps"><h3>{e(section_title(s))}</h3>')
            body += [f'<p class="note">{e(n)}</p>' for n in s.notes]
            body += [_img(p) for p in section_plots[k]]
            body += [_html_table(tab) for tab in section_tables(s, board.conf, board.reps, board.method)]
            body.append("</section>")
    body += [f'<h2 id="ladder">Ladder ({e(LADDER_LABEL)})</h2>', _html_table(ladder_table(board.ladder))]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>osrl_arena leaderboard</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
