"""Campaign report: figures per tree x piece count x reality gap, the paper's Table 1 beside
ours, the issue's targets, failure reasons, `table.md`, `table.csv` and PNG plots.

Success rates count every run (a crashed or timed-out run is a failure). Times (`singulation_s`
mean / SD / CV) are over the successful runs only: a failed run's time measures how far it
got, not how long singulation takes. Action counts are means over every run. Planning time per
decision = total planning wall time / total decisions (scatters + pushes + picks). SD is the
sample SD; CV = SD / mean.
"""

from __future__ import annotations

import csv
import math
import re
import statistics
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from soma_bt.behaviours.context import clean_name
from soma_bt.bench.campaign import BUILT_IN_CELL, row_cell
from soma_bt.bench.judge import reason_kind

TREE_ORDER = ("hybrid", "pure_push", "scatter_once")
PLOTS = ("success_rates.png", "singulation_times.png", "push_counts.png")


@dataclass(frozen=True)
class PaperTable1Row:
    """One row of the paper's Table 1 (real UR5, 7 pieces, 2-D formations)."""

    experiments: int
    successes: int
    mean_time_s: float
    sd_time_s: float
    cv_percent: float


@dataclass(frozen=True)
class PaperFigures:
    """Khan et al., Appl. Sci. 2020, 10, 9153: Table 1 and the claims of its section 6."""

    hybrid: PaperTable1Row = PaperTable1Row(5, 5, 6.71, 2.13, 31.84)
    pure_push: PaperTable1Row = PaperTable1Row(5, 5, 30.28, 2.69, 8.88)
    time_ratio: float = 4.5
    pure_push_pushes: tuple[int, ...] = (10, 7, 7)
    pure_push_mean_pushes: float = 7.0
    hybrid_scatters: float = 1.0
    hybrid_pushes: float = 1.0
    scatter_once_time_s: float = 0.5
    scatter_once_7_successes: tuple[int, int] = (1, 7)


PAPER = PaperFigures()


@dataclass(frozen=True)
class Target:
    """A target of the benchmark issue for one tree and piece count."""

    tree: str
    pieces: int
    figure: str  # "success", "pushes" or "ratio"
    bound: float
    at_least: bool

    def text(self) -> str:
        """The target as text."""
        op = "≥" if self.at_least else "≤"
        what = {"success": "success", "pushes": "mean pushes",
                "ratio": "singulation_s pure_push / hybrid"}[self.figure]
        unit = " %" if self.figure == "success" else ""
        value = f"{self.bound * 100:.0f}" if self.figure == "success" else f"{self.bound:g}"
        return f"{self.tree}, {self.pieces} pieces: {what} {op} {value}{unit}"


TARGETS = (
    Target("hybrid", 7, "success", 0.95, True),
    Target("hybrid", 7, "pushes", 1.5, False),
    Target("pure_push", 7, "success", 0.95, True),
    Target("pure_push", 7, "ratio", 3.0, True),
    Target("scatter_once", 3, "success", 0.95, True),
    Target("scatter_once", 4, "success", 0.95, True),
    Target("scatter_once", 7, "success", 0.40, True),
)


@dataclass
class GroupStats:
    """The benchmark figures of one tree x piece count x gap."""

    tree: str
    pieces: int
    gap: float
    runs: int
    successes: int
    errors: int
    success_rate: float
    singulation_mean_s: float | None
    singulation_sd_s: float | None
    singulation_cv_percent: float | None
    scatters_mean: float
    pushes_mean: float
    picks_mean: float
    planning_per_decision_s: float | None
    wall_per_run_s: float | None


@dataclass
class Ratio:
    """Mean singulation_s of pure_push over hybrid on the same formation, seed and gap."""

    ratio: float | None
    pairs: int
    pure_push_mean_s: float | None
    hybrid_mean_s: float | None


def _tree_rank(tree: str) -> tuple[int, str]:
    return (TREE_ORDER.index(tree) if tree in TREE_ORDER else len(TREE_ORDER), tree)


def _mean(xs: Sequence[float]) -> float | None:
    return statistics.fmean(xs) if xs else None


def group_rows(rows: Iterable[dict]) -> dict[tuple[str, int, float], list[dict]]:
    """Rows by (tree, pieces, gap), in report order."""
    groups: dict[tuple[str, int, float], list[dict]] = defaultdict(list)
    for row in rows:
        groups[(row["tree"], int(row["pieces"]), float(row["gap"]))].append(row)
    return {k: groups[k] for k in sorted(groups, key=lambda k: (_tree_rank(k[0]), k[1], k[2]))}


def summarise(tree: str, pieces: int, gap: float, rows: Sequence[dict]) -> GroupStats:
    """The figures of one group of rows."""
    ok = [r for r in rows if r["success"]]
    times = [float(r["times"]["singulation_s"]) for r in ok
             if r["times"].get("singulation_s") is not None]
    mean = _mean(times)
    sd = statistics.stdev(times) if len(times) > 1 else None
    cv = sd / mean * 100.0 if sd is not None and mean else None
    planning = [float(r["times"]["planning_s"]) for r in rows
                if r["times"].get("planning_s") is not None]
    decisions = sum(int(r["decisions"]) for r in rows
                    if r["times"].get("planning_s") is not None)
    walls = [float(r["times"]["wall_s"]) for r in rows if r["times"].get("wall_s") is not None]

    def count(name: str) -> float:
        return statistics.fmean(float(r["counts"][name]) for r in rows)

    return GroupStats(
        tree, pieces, gap, len(rows), len(ok),
        sum(r["status"] in ("ERROR", "TIMEOUT") for r in rows), len(ok) / len(rows),
        mean, sd, cv, count("scatters"), count("pushes"), count("picks"),
        sum(planning) / decisions if decisions else None, _mean(walls))


def aggregate(rows: Iterable[dict]) -> list[GroupStats]:
    """GroupStats of every tree x piece count x gap present."""
    return [summarise(*k, v) for k, v in group_rows(rows).items()]


def paired_ratio(rows: Iterable[dict], gap: float | None = None,
                 pieces: int | None = 7) -> Ratio:
    """pure_push / hybrid mean singulation_s over the (formation, seed, gap) where both
    succeeded (optionally one gap, one piece count)."""
    runs: dict[str, dict[tuple, float]] = {"hybrid": {}, "pure_push": {}}
    for r in rows:
        if (r["tree"] in runs and r["success"] and (gap is None or float(r["gap"]) == gap)
                and (pieces is None or int(r["pieces"]) == pieces)):
            runs[r["tree"]][(r["formation"], r["seed"], float(r["gap"]))] = float(
                r["times"]["singulation_s"])
    both = sorted(set(runs["hybrid"]) & set(runs["pure_push"]))
    if not both:
        return Ratio(None, 0, None, None)
    pp = statistics.fmean(runs["pure_push"][k] for k in both)
    hy = statistics.fmean(runs["hybrid"][k] for k in both)
    return Ratio(pp / hy if hy > 0 else None, len(both), pp, hy)


# --------------------------------------------------------------------------------------------
# Text


def _f(x: float | None, digits: int = 2, unit: str = "") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else \
        f"{x:.{digits}f}{unit}"


def _rate(g: GroupStats | None) -> str:
    if g is None:
        return "–"
    return f"{g.successes}/{g.runs} ({g.success_rate * 100:.0f} %)"


def _time(g: GroupStats | None) -> str:
    if g is None or g.singulation_mean_s is None:
        return "–"
    return (f"{g.singulation_mean_s:.2f} s ({_f(g.singulation_sd_s, 2, ' s')}, "
            f"{_f(g.singulation_cv_percent, 1, ' %')})")


def main_table(groups: Sequence[GroupStats]) -> list[str]:
    """The per tree x pieces x gap table as Markdown lines."""
    lines = ["| tree | pieces | gap | runs | success | singulation_s mean | SD | CV | "
             "scatters | pushes | picks | planning s/decision | errors | wall s/run |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for g in groups:
        lines.append(
            f"| {g.tree} | {g.pieces} | {g.gap:g} | {g.runs} | {_rate(g)} | "
            f"{_f(g.singulation_mean_s, 2, ' s')} | {_f(g.singulation_sd_s, 2, ' s')} | "
            f"{_f(g.singulation_cv_percent, 1, ' %')} | {g.scatters_mean:.2f} | "
            f"{g.pushes_mean:.2f} | {g.picks_mean:.2f} | "
            f"{_f(g.planning_per_decision_s, 3, ' s')} | {g.errors} | "
            f"{_f(g.wall_per_run_s, 1, ' s')} |")
    return lines


def paper_table(rows: Sequence[dict], groups: Sequence[GroupStats]) -> list[str]:
    """The paper's Table 1 and text claims beside our figures, one column per gap."""
    gaps = sorted({g.gap for g in groups})
    by = {(g.tree, g.pieces, g.gap): g for g in groups}
    lines = ["| figure | paper (real UR5) | " + " | ".join(f"ours, gap {x:g}" for x in gaps)
             + " |", "|---|---|" + "---|" * len(gaps)]

    def row(label: str, paper: str, cell: Callable[[float], str]) -> None:
        lines.append(f"| {label} | {paper} | " + " | ".join(cell(x) for x in gaps) + " |")

    h, p = PAPER.hybrid, PAPER.pure_push
    for tree, ref in (("hybrid", h), ("pure_push", p)):
        row(f"{tree}, 7 pieces: successes", f"{ref.successes}/{ref.experiments}",
            lambda x, t=tree: _rate(by.get((t, 7, x))))
        row(f"{tree}: singulation time mean (SD, CV)",
            f"{ref.mean_time_s:.2f} s ({ref.sd_time_s:.2f} s, {ref.cv_percent:.1f} %)",
            lambda x, t=tree: _time(by.get((t, 7, x))))
    row("hybrid: scatters + pushes per run",
        f"{PAPER.hybrid_scatters:g} + ~{PAPER.hybrid_pushes:g}",
        lambda x: _actions(by.get(("hybrid", 7, x))))
    row("pure_push: pushes per run", f"~{PAPER.pure_push_mean_pushes:g} "
        f"({', '.join(map(str, PAPER.pure_push_pushes))})",
        lambda x: _f(getattr(by.get(("pure_push", 7, x)), "pushes_mean", None), 2))

    def ratio_cell(x: float) -> str:
        r = paired_ratio(rows, x)
        return "–" if r.ratio is None else f"{r.ratio:.2f} ({r.pairs} pairs)"

    row("singulation_s ratio pure_push / hybrid, same formations", f"{PAPER.time_ratio:g}",
        ratio_cell)
    for n in (3, 4):
        row(f"scatter_once, {n} pieces: successes", "all formations tried",
            lambda x, n=n: _rate(by.get(("scatter_once", n, x))))
    k, of = PAPER.scatter_once_7_successes
    row("scatter_once, 7 pieces: successes", f"{k} of {of} formations",
        lambda x: _rate(by.get(("scatter_once", 7, x))))
    row("scatter_once, 7 pieces: time", f"{PAPER.scatter_once_time_s:g} s",
        lambda x: _time(by.get(("scatter_once", 7, x))))
    return lines


def _actions(g: GroupStats | None) -> str:
    return "–" if g is None else f"{g.scatters_mean:.2f} + {g.pushes_mean:.2f}"


def target_table(rows: Sequence[dict], groups: Sequence[GroupStats]) -> list[str]:
    """The issue's targets, met or missed, per gap (only targets with data)."""
    gaps = sorted({g.gap for g in groups})
    by = {(g.tree, g.pieces, g.gap): g for g in groups}
    lines = ["| target | " + " | ".join(f"gap {x:g}" for x in gaps) + " |",
             "|---|" + "---|" * len(gaps)]
    for t in TARGETS:
        cells = []
        for x in gaps:
            if t.figure == "ratio":
                value = paired_ratio(rows, x, t.pieces).ratio
            else:
                g = by.get((t.tree, t.pieces, x))
                value = None if g is None else (g.success_rate if t.figure == "success"
                                                else g.pushes_mean)
            if value is None:
                cells.append("–")
                continue
            met = value >= t.bound if t.at_least else value <= t.bound
            shown = f"{value * 100:.0f} %" if t.figure == "success" else f"{value:.2f}"
            cells.append(f"{shown} {'met' if met else '**missed**'}")
        if any(c != "–" for c in cells):
            lines.append(f"| {t.text()} | " + " | ".join(cells) + " |")
    return lines


def pushes_left(groups: Sequence[Sequence[str]]) -> int:
    """Pushes the groups leave if each push parts one cluster in two: sum of (size - 1)."""
    return sum(len(g) - 1 for g in groups)


def _sizes(groups: Sequence[Sequence[str]]) -> str:
    return "+".join(str(n) for n in sorted((len(g) for g in groups), reverse=True))


def strike_table(rows: Sequence[dict]) -> list[str]:
    """What the strikes left, per group of runs with a strike (`groups_after_scatter`): the
    groups at the clearance, the isolated pieces, the pushes those groups leave, the pushes
    the runs took and the commonest group sizes."""
    lines = ["| tree | pieces | gap | strikes | groups | isolated | pushes the groups leave | "
             "pushes | commonest groups |", "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for (tree, pieces, gap), group in group_rows(rows).items():
        struck = [(r, g) for r in group if (g := r.get("groups_after_scatter")) is not None]
        if not struck:
            continue
        shapes = Counter(_sizes(g) for _, g in struck)
        lines.append(
            f"| {tree} | {pieces} | {gap:g} | {len(struck)} | "
            f"{statistics.fmean(len(g) for _, g in struck):.2f} | "
            f"{statistics.fmean(sum(len(x) == 1 for x in g) for _, g in struck):.2f} | "
            f"{statistics.fmean(pushes_left(g) for _, g in struck):.2f} | "
            f"{statistics.fmean(float(r['counts']['pushes']) for r, _ in struck):.2f} | "
            + ", ".join(f"{k} ×{n}" for k, n in shapes.most_common(4)) + " |")
    return lines


def strike_pays_table(rows: Sequence[dict]) -> list[str]:
    """hybrid against pure_push on the same (formation, seed, gap), both successful, by the
    largest group hybrid's strike left ("no strike" when it planned none)."""
    pure = {(r["formation"], r["seed"], float(r["gap"])): r for r in rows
            if r["tree"] == "pure_push" and r["success"]}
    cells: dict[tuple[int, float, int], list[tuple[dict, dict]]] = defaultdict(list)
    for r in rows:
        other = pure.get((r["formation"], r["seed"], float(r["gap"])))
        if r["tree"] != "hybrid" or not r["success"] or other is None:
            continue
        groups = r.get("groups_after_scatter")
        largest = max((len(g) for g in groups), default=0) if groups is not None else 0
        cells[(int(r["pieces"]), float(r["gap"]), largest)].append((r, other))
    lines = ["| pieces | gap | largest group after the strike | pairs | hybrid singulation_s | "
             "pure_push singulation_s | hybrid pushes | pure_push pushes |",
             "|---:|---:|---|---:|---:|---:|---:|---:|"]
    for (pieces, gap, largest), pairs in sorted(cells.items()):
        hy, pp = ([p[side] for p in pairs] for side in (0, 1))
        lines.append(f"| {pieces} | {gap:g} | {largest or 'no strike'} | {len(pairs)} | "
                     f"{_row_mean(hy, 'times', 'singulation_s'):.2f} s | "
                     f"{_row_mean(pp, 'times', 'singulation_s'):.2f} s | "
                     f"{_row_mean(hy, 'counts', 'pushes'):.2f} | "
                     f"{_row_mean(pp, 'counts', 'pushes'):.2f} |")
    return lines


def _row_mean(rows: Sequence[dict], part: str, name: str) -> float:
    return statistics.fmean(float(r[part][name]) for r in rows)


def short_error(error: str) -> str:
    """An error without its tree path, node UUIDs and bracketed details."""
    node, sep, message = error.partition(": ")
    if sep and "." in node and " " not in node:
        error = f"{clean_name(node).split('.')[-1]}: {message}"
    return re.sub(r"\[[^\]]*\]", "[…]", error)[:120]


def failure_table(rows: Sequence[dict]) -> list[str]:
    """Why runs failed, per group: reason categories and the commonest errors."""
    lines = ["| tree | pieces | gap | failed | tree said SUCCESS | reasons | commonest errors |",
             "|---|---:|---:|---:|---:|---|---|"]
    for (tree, pieces, gap), group in group_rows(rows).items():
        failed = [r for r in group if not r["success"]]
        if not failed:
            continue
        kinds = Counter(reason_kind(x) for r in failed for x in r["reasons"])
        errors = Counter(short_error(r["error"]) for r in failed if r.get("error"))
        said = sum(r["status"] == "SUCCESS" for r in failed)
        lines.append(f"| {tree} | {pieces} | {gap:g} | {len(failed)} | {said} | "
                     + ", ".join(f"{k} ×{n}" for k, n in kinds.most_common(6)) + " | "
                     + "; ".join(f"{e} ×{n}" for e, n in errors.most_common(3)) + " |")
    return lines


def render_markdown(rows: Sequence[dict], groups: Sequence[GroupStats],
                    title: str = "soma-bt benchmark") -> str:
    """table.md."""
    n_forms = len({(r["formation"], r["pieces"]) for r in rows})
    seeds = sorted({int(r["seed"]) for r in rows})
    parts = [f"# {title}", "",
             f"{len(rows)} runs on {_cell_label(rows)}, {n_forms} formations, seeds "
             f"{','.join(map(str, seeds))}. Success is judged from each run's true state "
             "(`soma_bt.bench.judge`: every piece picked while isolated and none lost; "
             "scatter_once: every piece isolated after the strike). Times are over successful "
             "runs; counts are means over all runs; "
             "planning s/decision = planning wall time / (scatters + pushes + picks); "
             "errors = runs that crashed or timed out. "
             f"Runs in flight at once: {_concurrency(rows)} (compute time is wall time, so "
             "concurrent runs sharing the cores inflate it). " + _params_note(rows), "",
             _host_note(rows), "",
             "## Results", "", *main_table(groups), "",
             "## Beside the paper", "",
             "Khan et al. 2020, Table 1 and section 6 (real UR5 cell, 2-D formations, 5 "
             "experiments per method). Our times are `singulation_s`: robot and compute time "
             "of everything but pick-and-place.", "",
             *paper_table(rows, groups), ""]
    targets = target_table(rows, groups)
    if len(targets) > 2:
        parts += ["## Targets", "", *targets, ""]
    strikes = strike_table(rows)
    if len(strikes) > 2:
        parts += ["## After the strike", "",
                  "The true state once the pieces came to rest after each strike: groups at "
                  "the clearance (an isolated piece is a group of one). Were each push to part "
                  "one cluster in two, groups of n1, ..., nk pieces would leave (n1 - 1) + ... "
                  "+ (nk - 1) pushes; the runs' pushes include those that give a tilted piece "
                  "room.", "", *strikes, ""]
        pays = strike_pays_table(rows)
        if len(pays) > 2:
            parts += ["When the strike pays: hybrid against pure_push on the same formation, "
                      "seed and gap (both successful), by the largest group hybrid's strike "
                      "left.", "", *pays, ""]
    failures = failure_table(rows)
    if len(failures) > 2:
        parts += ["## Failures", "", *failures, ""]
    parts += ["## Plots", "", *(f"![{p[:-4]}]({p})" for p in PLOTS), ""]
    return "\n".join(parts)


def _cell_label(rows: Sequence[dict]) -> str:
    """The simulated cell the runs used (`soma-bt bench --cell`; `campaign.row_cell`)."""
    cells = {row_cell(r)[0] for r in rows}
    files = sorted(cells - {BUILT_IN_CELL})
    if not files:
        return "the simulated cell"
    named = ", ".join(f"`{f}`" for f in files)
    if BUILT_IN_CELL not in cells:
        return f"the simulated cell of {named}" if len(files) == 1 else f"simulated cells: {named}"
    return f"simulated cells: {named} and the built-in one"


def _params_note(rows: Sequence[dict]) -> str:
    """Which physical parameters the runs planned with."""
    shifted = [r for r in rows if float(r["gap"]) > 0]
    estimated = sum(r.get("params", "nominal") != "nominal" for r in shifted)
    if not shifted:
        return "Every run plans with the cell's nominal parameters (= the reality at gap 0)."
    return (f"At reality gap > 0, {estimated} of {len(shifted)} runs plan with parameters "
            "estimated in their reality first (`soma-bt estimate`, once per seed and gap), "
            "the others with the nominal ones; at gap 0 the nominal values are the reality.")


def host_label(host: dict | None) -> str:
    """One line naming a row's host (`campaign.host_info`): CPU, numpy and its SIMD paths,
    pybullet, OpenCV."""
    if not host:
        return "unrecorded"
    simd = host.get("numpy_simd")
    return (f"{host.get('cpu')} ({host.get('machine')}), numpy {host.get('numpy')} with SIMD "
            f"{'+'.join(simd) if simd else 'baseline only'}, pybullet {host.get('pybullet')}, "
            f"OpenCV {host.get('opencv')}")


def _host_note(rows: Sequence[dict]) -> str:
    """Where the runs ran: a run replays its actions exactly only on the same CPU paths."""
    hosts = Counter(host_label(r.get("host")) for r in rows)
    if len(hosts) == 1:
        return (f"Host: {next(iter(hosts))}. A run replays exactly (the same actions, ticks "
                "and robot time) where numpy takes the same SIMD paths.")
    return ("Hosts (the rows mix them, so runs on different ones need not replay each "
            "other): " + "; ".join(f"{h} ×{n}" for h, n in hosts.most_common()) + ".")


def _concurrency(rows: Sequence[dict]) -> str:
    values = sorted({int(r.get("concurrency") or 1) for r in rows})
    return ", ".join(map(str, values)) or "–"


def write_csv(path: Path, groups: Sequence[GroupStats]) -> Path:
    """table.csv: one line per group, the GroupStats fields as columns."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([f.name for f in fields(GroupStats)])
        for g in groups:
            w.writerow(["" if v is None else (round(v, 5) if isinstance(v, float) else v)
                        for v in astuple(g)])
    return path


# --------------------------------------------------------------------------------------------
# Plots


def _label(tree: str, pieces: int) -> str:
    return f"{tree}\n{pieces} pieces"


def plot_success(path: Path, groups: Sequence[GroupStats]) -> Path:
    """Success rate per tree x pieces, one bar per gap, the paper's rates as diamonds."""
    cats = sorted({(g.tree, g.pieces) for g in groups}, key=lambda c: (_tree_rank(c[0]), c[1]))
    gaps = sorted({g.gap for g in groups})
    by = {(g.tree, g.pieces, g.gap): g for g in groups}
    fig = Figure(figsize=(max(6.0, 1.4 * len(cats) + 2), 4.2), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / max(len(gaps), 1)
    for j, gap in enumerate(gaps):
        xs, ys, ns = [], [], []
        for i, c in enumerate(cats):
            g = by.get((*c, gap))
            if g is not None:
                xs.append(i - 0.4 + width * (j + 0.5))
                ys.append(g.success_rate * 100)
                ns.append(g.runs)
        bars = ax.bar(xs, ys, width, label=f"ours, gap {gap:g}")
        ax.bar_label(bars, labels=[f"n={n}" for n in ns], fontsize=7)
    paper = {("hybrid", 7): 100.0, ("pure_push", 7): 100.0, ("scatter_once", 3): 100.0,
             ("scatter_once", 4): 100.0,
             ("scatter_once", 7): 100.0 * PAPER.scatter_once_7_successes[0]
             / PAPER.scatter_once_7_successes[1]}
    px = [i for i, c in enumerate(cats) if c in paper]
    if px:
        ax.plot(px, [paper[cats[i]] for i in px], "kD", label="paper")
    ax.set_xticks(range(len(cats)), [_label(*c) for c in cats], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 112)
    ax.set_title("Singulation success (judged from the true state)")
    ax.legend(fontsize=8, loc="lower left")
    fig.savefig(path, dpi=110)
    return path


def _grid(n: int, width: float, height: float, cols: int = 3) -> tuple[Figure, list]:
    n = max(n, 1)
    ncols = min(cols, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = list(fig.subplots(nrows, ncols, squeeze=False).ravel())
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes


def plot_times(path: Path, rows: Sequence[dict]) -> Path:
    """singulation_s of successful runs, one panel per tree, a box per pieces x gap; the
    paper's mean ± SD beside the 7-piece boxes."""
    groups = group_rows(r for r in rows if r["success"])
    trees = sorted({k[0] for k in groups}, key=_tree_rank)
    fig, axes = _grid(len(trees), 5.0, 4.0)
    refs = {"hybrid": PAPER.hybrid, "pure_push": PAPER.pure_push}
    for ax, tree in zip(axes, trees, strict=False):
        keys = [k for k in groups if k[0] == tree]
        ax.boxplot([[float(r["times"]["singulation_s"]) for r in groups[k]] for k in keys],
                   showmeans=True)
        ax.set_xticks(range(1, len(keys) + 1),
                      [f"{n} pcs\ngap {g:g}\nn={len(groups[(t, n, g)])}" for t, n, g in keys],
                      fontsize=7)
        xs = [i + 1.35 for i, k in enumerate(keys) if k[1] == 7]
        if tree in refs and xs:
            ref = refs[tree]
            ax.errorbar(xs, [ref.mean_time_s] * len(xs), yerr=ref.sd_time_s, fmt="kD", ms=4,
                        capsize=3, label="paper (mean ± SD)")
            ax.legend(fontsize=7)
        ax.set_title(tree, fontsize=9)
        ax.set_ylim(bottom=0)
        ax.set_ylabel("singulation_s (s)")
    if not trees:
        axes[0].text(0.5, 0.5, "no successful runs", ha="center", transform=axes[0].transAxes)
    fig.suptitle("Singulation time of successful runs")
    fig.savefig(path, dpi=110)
    return path


def plot_pushes(path: Path, rows: Sequence[dict]) -> Path:
    """Pushes per run (all runs), one panel per picking tree x pieces, bars per gap, the
    paper's mean for 7 pieces as a dashed line."""
    groups = group_rows(r for r in rows if r["tree"] != "scatter_once")
    panels = sorted({(t, n) for t, n, _ in groups}, key=lambda c: (_tree_rank(c[0]), c[1]))
    fig, axes = _grid(len(panels), 4.0, 3.2)
    ref = {"hybrid": PAPER.hybrid_pushes, "pure_push": PAPER.pure_push_mean_pushes}
    for ax, (tree, n) in zip(axes, panels, strict=False):
        gaps = [k for k in groups if k[:2] == (tree, n)]
        top = max(int(r["counts"]["pushes"]) for k in gaps for r in groups[k])
        if tree in ref and n == 7:
            top = max(top, int(math.ceil(ref[tree])))
            ax.axvline(ref[tree], color="k", ls="--", label="paper mean")
        width = 0.8 / len(gaps)
        for j, k in enumerate(gaps):
            counts = Counter(int(r["counts"]["pushes"]) for r in groups[k])
            xs = list(range(top + 1))
            ax.bar([x - 0.4 + width * (j + 0.5) for x in xs], [counts.get(x, 0) for x in xs],
                   width, label=f"gap {k[2]:g} (n={len(groups[k])})")
        ax.set_xticks(range(0, top + 1, max(1, (top + 10) // 10)))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlim(-0.6, top + 0.6)
        ax.set_title(f"{tree}, {n} pieces", fontsize=9)
        ax.set_xlabel("pushes per run")
        ax.set_ylabel("runs")
        ax.legend(fontsize=7)
    if not panels:
        axes[0].text(0.5, 0.5, "no picking-tree runs", ha="center",
                     transform=axes[0].transAxes)
    fig.suptitle("Pushes per run")
    fig.savefig(path, dpi=110)
    return path


def write_report(out_dir: Path, rows: Sequence[dict]) -> list[Path]:
    """table.md, table.csv and the plots of these rows, in `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = aggregate(rows)
    md = out_dir / "table.md"
    md.write_text(render_markdown(rows, groups), encoding="utf-8")
    return [md, write_csv(out_dir / "table.csv", groups),
            plot_success(out_dir / PLOTS[0], groups), plot_times(out_dir / PLOTS[1], rows),
            plot_pushes(out_dir / PLOTS[2], rows)]
