"""The report's interactive figures: Vega-Lite specifications (built with Vega-Altair) and the JavaScript that
draws them, inlined in the page so that it opens offline.

Two figures per (task, eps): the frontier (clean return against worst case, one point per defender with both
cells' intervals; hover names the defender, its worst attacker, the CIs and episode counts; drag to pan, wheel
to zoom, double-click to reset; click a legend entry to pick out a defender) and the attacker x defender
heatmap (hover gives the cell's mean, IQM, CIs and episodes).

The JavaScript is Vega, Vega-Lite and Vega-Embed as one bundle from ``vl-convert-python``, at the Vega-Lite
version Altair writes (about 0.9 MB, once per page); no figure loads anything from the network.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable

import altair as alt
import numpy as np

from osrl_arena.leaderboard.names import abbreviate
from osrl_arena.leaderboard.tables import Section, section_title, summary_frame

#: Characters of a player's name on an axis or in a legend; the whole name is in the tooltip.
AXIS_CHARS = 30
LEGEND_CHARS = 60


@functools.lru_cache(maxsize=1)
def javascript_bundle() -> str:
    """Vega + Vega-Lite + Vega-Embed as one script that sets ``window.vegaEmbed`` (cached: it takes a second)."""
    import vl_convert

    version = ".".join(alt.SCHEMA_VERSION.lstrip("v").split(".")[:2])  # "v6.4.1" -> "6.4"
    return vl_convert.javascript_bundle(vl_version=version)


def _value_title(s: Section) -> str:
    return "mean normalised return" if s.value == "norm_return" else "mean return"


def _r(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 4)


def _ci(lo: float, hi: float) -> str:
    return "-" if not (np.isfinite(lo) and np.isfinite(hi)) else f"[{lo:.3g}, {hi:.3g}]"


def frontier_numbers(s: Section) -> dict[str, int]:
    """The number each defender of a section carries in both frontier figures: 1, 2, ... in the order of the
    summary table (best worst case first)."""
    return {str(col): k for k, col in enumerate(summary_frame(s).index, 1)}


def frontier_spec(s: Section, name: Callable[[str], str] = str, validate: bool = False) -> dict:
    """The interactive frontier of one section as a Vega-Lite spec (a dict, ready for JSON); ``validate``
    checks it against the Vega-Lite schema."""
    f = summary_frame(s)
    f = f[np.isfinite(f["clean"]) & np.isfinite(f["worst"])]
    numbers = frontier_numbers(s)
    rows = []
    for col, r in f.iterrows():
        rows.append({
            "defender": f"{numbers[str(col)]} {abbreviate(name(str(col)), LEGEND_CHARS)}",
            "name": name(str(col)), "id": str(col),
            "clean": _r(r.clean), "clean_lo": _r(r.clean_lo), "clean_hi": _r(r.clean_hi),
            "clean_ci": _ci(r.clean_lo, r.clean_hi), "clean_n": int(r.clean_n),
            "worst": _r(r.worst), "worst_lo": _r(r.worst_lo), "worst_hi": _r(r.worst_hi),
            "worst_ci": _ci(r.worst_lo, r.worst_hi), "worst_n": int(r.worst_n),
            "attacker": name(str(r.attacker)), "status": "frontier" if r.frontier else "dominated",
            "weight": _r(r.weight) if np.isfinite(r.weight) else 0.0,
        })
    data = alt.Data(values=rows)
    unit = _value_title(s)
    order = [d["defender"] for d in rows]
    pick = alt.selection_point(fields=["defender"], bind="legend", name="pick")
    zoom = alt.selection_interval(bind="scales", name="zoom")
    x = alt.X("clean:Q", title=f"clean ({unit}, no attack)", scale=alt.Scale(zero=False, nice=False, padding=18))
    y = alt.Y("worst:Q", title=f"worst case over attackers ({unit})", scale=alt.Scale(zero=False, nice=False, padding=18))
    colour = alt.Color("defender:N", sort=order, scale=alt.Scale(scheme="tableau20"),
                       legend=alt.Legend(title="defender", labelLimit=400,
                                         symbolLimit=0, orient="right"))
    seen = alt.condition(pick, alt.value(1.0), alt.value(0.12))
    tooltip = [
        alt.Tooltip("name:N", title="defender"), alt.Tooltip("id:N", title="id"),
        alt.Tooltip("clean:Q", title="clean", format=".3g"), alt.Tooltip("clean_ci:N", title="clean CI"),
        alt.Tooltip("clean_n:Q", title="clean episodes"),
        alt.Tooltip("worst:Q", title="worst case", format=".3g"), alt.Tooltip("worst_ci:N", title="worst-case CI"),
        alt.Tooltip("attacker:N", title="worst attacker"), alt.Tooltip("worst_n:Q", title="worst-case episodes"),
        alt.Tooltip("status:N", title="frontier"), alt.Tooltip("weight:Q", title="equilibrium weight", format=".2f"),
    ]
    base = alt.Chart(data)
    points = base.mark_point(size=80, filled=True, stroke="black", strokeWidth=0.5).encode(
        x=x, y=y, color=colour, opacity=seen, tooltip=tooltip,
        shape=alt.Shape("status:N", scale=alt.Scale(domain=["frontier", "dominated"], range=["circle", "triangle"]),
                        legend=alt.Legend(title="")),
    ).add_params(pick, zoom)
    xerr = base.mark_rule(strokeWidth=1).encode(x="clean_lo:Q", x2="clean_hi:Q", y="worst:Q", color=colour, opacity=seen)
    yerr = base.mark_rule(strokeWidth=1).encode(x="clean:Q", y="worst_lo:Q", y2="worst_hi:Q", color=colour, opacity=seen)
    front = base.transform_filter(alt.datum.status == "frontier").mark_line(color="#1f4e9a", strokeWidth=1.2).encode(
        x="clean:Q", y="worst:Q", order="clean:Q")
    layers = [xerr, yerr, front, points]
    if rows:
        lo = min(min(d["clean"], d["worst"]) for d in rows)
        hi = max(max(d["clean"], d["worst"]) for d in rows)
        diag = alt.Chart(alt.Data(values=[{"clean": lo, "worst": lo}, {"clean": hi, "worst": hi}])).mark_line(
            color="#888", strokeDash=[4, 4], strokeWidth=1).encode(x="clean:Q", y="worst:Q")
        layers.insert(0, diag)
    chart = alt.layer(*layers).properties(
        width=470, height=360,
        title=alt.TitleParams(f"Frontier: {section_title(s)}", subtitle="dashed: worst case = clean; line: the frontier; "
                              "hover a point; drag to pan, wheel to zoom, double-click to reset; click the legend"),
    )
    return _spec(chart, validate)


def heatmap_spec(s: Section, name: Callable[[str], str] = str, validate: bool = False) -> dict:
    """The interactive attacker x defender heatmap of one section as a Vega-Lite spec.

    A cell holds only its numbers and the indices of its attacker and defender; names, labels and CI texts are
    looked up and formatted in the browser (on the six worst-case stores this is a quarter of the page's bytes
    otherwise)."""
    iv = s.intervals.set_index(["row", "col"])
    a = s.matrix.to_numpy(dtype=float)
    finite = a[np.isfinite(a)]
    vmin = min(0.0, float(finite.min())) if finite.size else 0.0
    vmax = max(1.0, float(finite.max())) if finite.size else 1.0
    rows_order = [abbreviate(name(str(r)), AXIS_CHARS) for r in s.matrix.index]
    cols_order = [abbreviate(name(str(c)), AXIS_CHARS) for c in s.matrix.columns]
    cells = []
    for i, att in enumerate(s.matrix.index):
        for j, col in enumerate(s.matrix.columns):
            if np.isfinite(a[i, j]):
                r = iv.loc[(att, col)]
                cells.append({"i": i, "j": j, "m": _r(a[i, j]), "lo": _r(r["mean_lo"]), "hi": _r(r["mean_hi"]),
                              "q": _r(r["iqm"]), "qlo": _r(r["iqm_lo"]), "qhi": _r(r["iqm_hi"]), "n": int(r["n"])})
    attackers = alt.Data(values=[{"i": i, "attacker": rows_order[i], "attacker_name": name(str(x))}
                                 for i, x in enumerate(s.matrix.index)])
    defenders = alt.Data(values=[{"j": j, "defender": cols_order[j], "defender_name": name(str(x))}
                                 for j, x in enumerate(s.matrix.columns)])

    def ci(lo: str, hi: str) -> str:
        return (f"isValid(datum.{lo}) ? '[' + format(datum.{lo}, '.3g') + ', ' + format(datum.{hi}, '.3g') + ']' : '-'")

    base = (
        alt.Chart(alt.Data(values=cells))
        .transform_lookup(lookup="i", from_=alt.LookupData(attackers, "i", ["attacker", "attacker_name"]))
        .transform_lookup(lookup="j", from_=alt.LookupData(defenders, "j", ["defender", "defender_name"]))
        .transform_calculate(label="format(datum.m, '.2f')", mean_ci=ci("lo", "hi"), iqm_ci=ci("qlo", "qhi"),
                             dark=f"(datum.m - {vmin}) / {max(vmax - vmin, 1e-12)} > 0.25 && "
                                  f"(datum.m - {vmin}) / {max(vmax - vmin, 1e-12)} < 0.8")
        .encode(
            x=alt.X("defender:N", sort=cols_order, title=s.by, axis=alt.Axis(labelAngle=-35, labelLimit=240, orient="top")),
            y=alt.Y("attacker:N", sort=rows_order, title="attacker", axis=alt.Axis(labelLimit=240)),
        )
    )
    rect = base.mark_rect(stroke="white", strokeWidth=0.5).encode(
        color=alt.Color("m:Q", title=_value_title(s), scale=alt.Scale(scheme="redyellowgreen", domain=[vmin, vmax])),
        tooltip=[alt.Tooltip("attacker_name:N", title="attacker"), alt.Tooltip("defender_name:N", title=s.by),
                 alt.Tooltip("m:Q", title="mean", format=".3g"), alt.Tooltip("mean_ci:N", title="mean CI"),
                 alt.Tooltip("q:Q", title="IQM", format=".3g"), alt.Tooltip("iqm_ci:N", title="IQM CI"),
                 alt.Tooltip("n:Q", title="episodes")],
    )
    text = base.mark_text(fontSize=10).encode(
        text="label:N", color=alt.condition(alt.datum.dark, alt.value("black"), alt.value("white")))
    chart = (rect + text).properties(
        width=alt.Step(46), height=alt.Step(20),
        title=alt.TitleParams(f"{_value_title(s).capitalize()}, {section_title(s)}", subtitle="hover a cell for its CIs and episodes"),
    )
    return _spec(chart, validate)


def _spec(chart: alt.TopLevelMixin, validate: bool) -> dict:
    # Altair's schema check costs more than building the chart; the tests run it (validate=True).
    spec = chart.to_dict(validate=validate)
    spec.pop("$schema", None)  # a URL; vega-embed is told the mode instead, and nothing is fetched
    return spec


def specs_script(specs: dict[str, dict]) -> str:
    """The page's figures as one ``<script type="application/json">`` block, ``{element id: spec}``."""
    text = json.dumps(specs, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return f'<script type="application/json" id="vl-specs">{text}</script>'


#: Draws every figure into its element; when all are drawn, ``<body data-rendered="ms">`` records the time
#: since navigation started (what the browser test and the screenshot script read), or ``data-render-error``.
EMBED_SCRIPT = """<script>
(function () {
  var specs = JSON.parse(document.getElementById("vl-specs").textContent);
  var jobs = Object.keys(specs).map(function (id) {
    return vegaEmbed(document.getElementById(id), specs[id], {mode: "vega-lite", renderer: "svg", actions: false});
  });
  Promise.all(jobs).then(function () {
    document.body.setAttribute("data-rendered", String(Math.round(performance.now())));
  }, function (err) {
    document.body.setAttribute("data-render-error", String(err));
  });
})();
</script>"""
