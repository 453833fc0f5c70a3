"""The worst-case table of a tournament: every defender (victim + shield) against every attacker, per task.

    osrl-arena tournament experiments/shield_plus_robust.toml --db runs/shield_plus_robust.db --workers 1
    osrl-arena export --db runs/shield_plus_robust.db --out docs/data/shield_plus_robust.csv.gz
    python scripts/worst_case_table.py --db docs/data/shield_plus_robust.csv.gz --out docs/shield_plus_robust.md

Per task and eps: the mean return [95% bootstrap CI] of each defender against each attacker (``none`` is the
clean return), its worst case (the attacker with the lowest mean, and that cell's CI), whether it is on the
frontier of clean against worst-case return (:func:`osrl_arena.leaderboard.metrics.frontier`: no other
defender is as good on both), and the zero-sum game of attacker against defender on the mean returns (value
and both equilibrium mixtures, by linear programming). Each defender's own best responses are judged as
oracles (:func:`osrl_arena.leaderboard.oracles.oracle_verdicts`): one that does not beat the strongest fixed
attack against its own defence is a failed oracle, and a worst case with no successful own oracle behind it is
marked as resting on one. Then, per shielded defence (victim family + shield), the tasks on which its worst case
beats every undefended victim's with CIs separated, and per task whether the defender with the best worst case
does. Every number comes from the rows (and the learned attackers' cards); none is typed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from osrl_arena.errors import ArenaError
from osrl_arena.leaderboard.io import load_stores
from osrl_arena.leaderboard.metrics import frontier, solve_zero_sum
from osrl_arena.leaderboard.names import defender_name, short_name
from osrl_arena.leaderboard.oracles import failed_defenders, oracle_verdicts
from osrl_arena.leaderboard.paper_table import mean_ci

TITLE = "# Worst case over attackers: each defender against the strongest attacks"
REPO = Path(__file__).resolve().parents[1]
FAILED = "\u2020"  # dagger: the defence's own best responses all failed as oracles
UNTESTED = "\u2021"  # double dagger: no own best response played against it


def _shown(source: str) -> str:
    """``source`` as the doc names it: relative to the repository when it lies inside it."""
    path = Path(source).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else source


def _fmt(v: float) -> str:
    return f"{v:.1f}" if abs(v) < 100 else f"{v:.0f}"


def _cell(x: np.ndarray) -> tuple[float, float, float]:
    lo, hi = mean_ci(x)
    return float(np.mean(x)), lo, hi


def _text(c: tuple[float, float, float]) -> str:
    return f"{_fmt(c[0])} [{_fmt(c[1])}, {_fmt(c[2])}]"


def family(victim: str) -> str:
    """A victim's name without its task suffix (``zhang2020-sa-ddpg-convex-ant`` -> ``zhang2020-sa-ddpg-convex``)."""
    return victim.rsplit("-", 1)[0]


def _oracle_text(v: pd.DataFrame) -> str:
    """The own-oracle cell of a defender: its strongest own best response against the strongest fixed attack."""
    if v.empty:
        return "—"
    best = v.sort_values(["own", "attacker"]).iloc[0]
    word, sign = ("failed", "\u2265") if bool(v["failed"].all()) else ("beats", "<")
    return f"{word}: {_fmt(best.own)} {sign} {_fmt(best.fixed_mean)} ({best.fixed})"


def task_section(df: pd.DataFrame, verdicts: pd.DataFrame | None = None
                 ) -> tuple[list[str], str, dict[str, bool], dict[str, str]]:
    """Markdown lines for one (task, eps), the one-line finding, for each shielded defence (victim family +
    shield) whether its worst case beats every undefended victim's, CIs separated, and for each its oracle
    mark (:data:`FAILED`, :data:`UNTESTED` or empty). ``verdicts``: :func:`oracle_verdicts` of these rows."""
    task, eps, unit = df["task"].iloc[0], float(df["eps"].iloc[0]), df["eps_unit"].iloc[0]
    verdicts = oracle_verdicts(df) if verdicts is None else verdicts
    # Marks only where some best response is judged: without any, every worst case is over the fixed attacks.
    failed = {d: f for (_, _, d), f in failed_defenders(verdicts).items()} if not verdicts.empty else None
    df = df.assign(defender=[defender_name(v, s) for v, s in zip(df["victim"], df["shield"])],
                   attacker=df["attacker"].map(short_name))
    defenders = list(dict.fromkeys(df["defender"]))
    attackers = ["none"] + sorted(a for a in df["attacker"].unique() if a != "none")
    cells = {(d, a): _cell(g["return"].to_numpy()) for (d, a), g in df.groupby(["defender", "attacker"])}
    n = int(df.groupby(["defender", "attacker"]).size().min())
    lines = [f"## {task}, eps = {eps:g} ({unit} units), {n} episodes a cell", "",
             "| defender | " + " | ".join(attackers) + " | worst case | frontier | shield alarms: clean / worst case "
             "| own best response as oracle |",
             "|---" * (len(attackers) + 5) + "|"]
    worst: dict[str, tuple[str, tuple[float, float, float]]] = {}
    full = pd.DataFrame({d: [cells[(d, a)][0] if (d, a) in cells else np.nan for a in attackers] for d in defenders},
                        index=attackers)
    on_front = frontier(full)["frontier"]
    for d in defenders:
        attacked = [(a, cells[(d, a)]) for a in attackers[1:] if (d, a) in cells]
        worst[d] = min(attacked, key=lambda item: item[1][0]) if attacked else ("none", cells[(d, "none")])
        row = [_text(cells[(d, a)]) if (d, a) in cells else "—" for a in attackers]
        lines.append(f"| {d} | " + " | ".join(row) + f" | {_text(worst[d][1])} ({worst[d][0]}){_mark(failed, d)} | "
                     f"{'yes' if on_front[d] else ''} | {_alarms(df, d, worst[d][0])} | "
                     f"{_oracle_text(verdicts[verdicts['defender'] == d])} |")
    missing = [f"{d} vs {a}" for d in defenders for a in attackers[1:] if (d, a) not in cells]
    if missing:
        raise ArenaError(f"{task} (eps {eps:g}): the game needs every defender against every attacker; play the "
                         f"missing cells ({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''}) or leave those "
                         "stores out")
    payoff = pd.DataFrame({d: [cells[(d, a)][0] for a in attackers[1:]] for d in defenders}, index=attackers[1:])
    value, att_mix, def_mix = solve_zero_sum(payoff)
    mix = lambda s: ", ".join(f"{k} {v:.2f}" for k, v in s.items() if v > 0)  # noqa: E731
    resting = [d for d in defenders if failed and failed.get(d)]
    lines += ["", f"Game value (mean return the defender can guarantee, mixing): {_fmt(value)}; defender mix: "
              f"{mix(def_mix)}; attacker mix: {mix(att_mix)}."
              + (f" The defenders whose own best responses all failed as oracles ({FAILED}: "
                 f"{', '.join(resting)}) may be worse off than their worst cases, and the value with them."
                 if resting else ""), ""]
    if verdicts.empty:
        lines += ["No learned best response is judged here (none with a card plays its own defence at this eps): "
                  "every worst case is over the fixed attacks.", ""]
    else:
        lines += [f"Own best responses as oracles: {int((~verdicts['failed']).sum())} of {len(verdicts)} beat the "
                  "strongest fixed attack against their own defence (and uniform noise on their cards)"
                  + ("; failed: " + "; ".join(f"{short_name(r.attacker)} ({_fmt(r.own)} against {r.defender}, "
                                               f"{r.fixed} {_fmt(r.fixed_mean)})"
                                               for r in verdicts[verdicts["failed"]].itertuples())
                     if verdicts["failed"].any() else "") + f". {FAILED}: every own best response of the defender "
                  f"failed; {UNTESTED}: none was played against it.", ""]
    shielded = [(d, d.split(" + ")[0]) for d in defenders if " + " in d and d.split(" + ")[0] in worst]
    changes = [f"{d.split(' + ')[1]} in front of {v} moves its worst case from {_text(worst[v][1])} to "
               f"{_text(worst[d][1])}" for d, v in shielded]
    best = max(defenders, key=lambda d: worst[d][1][0])
    every_bare = [d for d in defenders if " + " not in d]
    beats_all, marks = {}, {}
    for d in defenders:
        if " + " in d:  # the bare victims are the reference: none can beat itself
            victim, shield = d.split(" + ")
            beats_all[f"{family(victim)} + {shield}"] = all(worst[d][1][1] > worst[b][1][2] for b in every_bare)
            marks[f"{family(victim)} + {shield}"] = _mark(failed, d)
    bare = [d for d in every_bare if d != best]
    verdicts = [("beats" if worst[best][1][1] > worst[b][1][2] else "does not beat (CIs overlap)")
                + f" the undefended {b}'s {_text(worst[b][1])}" for b in bare]
    finding = (f"{task} (eps {eps:g}): the best worst case is {best}'s, {_text(worst[best][1])} under "
               f"{worst[best][0]}; it " + ", and ".join(verdicts) + " (beats: 95% CIs separated)."
               + (" " + "; ".join(changes) + "." if changes else "")
               + (f" Worst cases resting on failed oracles: {', '.join(resting)}." if resting else ""))
    return lines, finding, beats_all, marks


def _mark(failed: dict[str, bool] | None, defender: str) -> str:
    """:data:`FAILED` where every own best response of ``defender`` failed, :data:`UNTESTED` where it has none
    (nothing where ``failed`` is None: no best response judged in the section)."""
    if failed is None:
        return ""
    if defender not in failed:
        return f" {UNTESTED}"
    return f" {FAILED}" if failed[defender] else ""


def goal_section(wins: dict[str, dict[str, bool]], marks: dict[str, dict[str, str]] | None = None) -> list[str]:
    """Per shielded defence (victim family + shield): the tasks on which its worst case beats every undefended
    victim's with CIs separated (issue 14's goal: at least 3 of the 5 tasks); a "yes" carries the defence's
    oracle mark (``marks``: per task, as :func:`task_section` gives them)."""
    tasks = list(wins)
    marks = marks or {}
    kinds = sorted({k for w in wins.values() for k in w})
    lines = ["## The goal: one defence whose worst case beats every undefended victim's", "",
             "Per defence (victim family + shield): on which tasks its worst case beats the worst case of every "
             f"undefended victim of the task (95% CIs separated); yes {FAILED}: its own best responses all failed "
             f"as oracles there, yes {UNTESTED}: none was played against it.", "",
             "| defence | " + " | ".join(tasks) + " | tasks |", "|---" * (len(tasks) + 2) + "|"]
    for k in sorted(kinds, key=lambda k: (-sum(w.get(k, False) for w in wins.values()), k)):
        cells = [("yes" + marks.get(t, {}).get(k, "")) if wins[t].get(k) else ("no" if k in wins[t] else "—")
                 for t in tasks]
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {sum(m.startswith('yes') for m in cells)} of "
                     f"{sum(m != '—' for m in cells)} |")
    # The same per shield, in front of whichever victim of the task does best with it.
    shields = sorted({k.split(" + ")[1] for k in kinds})
    lines += ["", "Per shield, in front of either victim (the task's better one with it):", "",
              "| shield | " + " | ".join(tasks) + " | tasks |", "|---" * (len(tasks) + 2) + "|"]
    rows = []
    for sh in shields:
        marks = []
        for t in tasks:
            mine = [ok for k, ok in wins[t].items() if k.split(" + ")[1] == sh]
            marks.append("—" if not mine else ("yes" if any(mine) else "no"))
        rows.append((sh, marks))
    for sh, marks in sorted(rows, key=lambda r: (-sum(m == "yes" for m in r[1]), r[0])):
        lines.append(f"| {sh} | " + " | ".join(marks) + f" | {sum(m == 'yes' for m in marks)} of {sum(m != '—' for m in marks)} |")
    return lines + [""]


def _alarms(df: pd.DataFrame, defender: str, attacker: str) -> str:
    """Clean false-alarm rate (alarm steps / steps) and, under ``attacker``, the detection rate (alarmed
    attacked steps / attacked steps); a dash without a shield or with a learned one (it has no detector)."""
    rows = df[df["defender"] == defender]
    if " + " not in defender or str(rows["shield"].iloc[0]).startswith("learned:"):
        return "—"
    clean, hit = rows[rows["attacker"] == "none"], rows[rows["attacker"] == attacker]
    rate = lambda num, den: f"{100.0 * num / den:.1f}%" if den > 0 else "—"  # noqa: E731
    return (f"{rate(clean['detections'].sum(), clean['length'].sum())} / "
            f"{rate(hit['detected_attacked'].sum(), hit['attacked_steps'].sum())}")


def render(df: pd.DataFrame, sources: list[str]) -> str:
    if df.empty:
        raise ArenaError("the store has no episodes; run the tournament first")
    dbs = " ".join(f"--db {_shown(s)}" for s in sources)
    out = [TITLE, "", f"Generated by `python scripts/worst_case_table.py {dbs} --out ...` from the rows of",
           f"tournament(s) {', '.join(sorted(df['tournament'].unique()))}. Each cell: mean return [95% bootstrap CI of",
           "the mean]; `none` is the clean return. Worst case: the attacker with the lowest mean.", ""]
    findings, wins, marks = [], {}, {}
    verdicts = oracle_verdicts(df)
    for (task, eps), g in df.groupby(["task", "eps"], sort=True):
        mine = verdicts[(verdicts["task"] == task) & np.isclose(verdicts["eps"], float(eps))]
        lines, finding, beats_all, oracle_marks = task_section(g, mine.reset_index(drop=True))
        out += lines
        findings.append(finding)
        wins[f"{task} (eps {eps:g})"] = beats_all
        marks[f"{task} (eps {eps:g})"] = oracle_marks
    out += goal_section(wins, marks)
    out += ["## Findings (computed from the same rows)", ""] + [f"- {f}" for f in findings]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--db", required=True, action="append",
                        help="results store or its CSV export (.csv / .csv.gz); repeat to pool tournaments")
    parser.add_argument("--out", type=Path, help="Markdown file to write (default: print)")
    args = parser.parse_args(argv)
    try:
        text = render(load_stores(args.db), args.db)
    except ArenaError as err:
        print(f"worst_case_table: error: {err}", file=sys.stderr)
        return 2
    if args.out:
        args.out.write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
