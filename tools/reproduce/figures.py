"""The reproduce figures: the paper's figures of single runs and the table figures.

    dmpc reproduce figures      # runs what the paper's figures need, writes them to docs/figures/paper/

The figure functions below take runs (`Trace`) or table rows and return a matplotlib Figure; they run nothing and
write nothing (tools.reproduce.report runs and saves them), so tests build them from synthetic runs. Every artist
drawn for a codec carries the codec's name as its gid. Their shared look (each codec's colour, marker, how an upper
bound is drawn) is tools.reproduce.style; what a reader would trip over, tools.reproduce.defects (`figure_defects`,
re-exported here with the style's names, as the figures' public interface).

Why one module of about 520 lines: the nine figures share their drawing helpers (panels, paths, value traces,
legends, the paper's marks); each figure is one function of its own.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib import colormaps

from dmpc.formation import DT_S, desired_poses
from tools.reproduce.defects import EMPTY_SHARE, figure_defects  # noqa: F401 - the figures' public interface
from tools.reproduce.style import (  # noqa: F401 - the figures' public interface
    BOUND_GID,
    BOUND_MARKER,
    CODEC_ORDER,
    PAPER_BOUND,
    STYLE_KEY,
    VARIANT_SUFFIX,
    _bound_style,
    _rgba,
    codec_marker,
    codec_style,
)

# The paper's figures of single runs. A Trace is what they need of a closed-loop run (dmpc.closed_loop's
# SimulationResult holds more); tools.reproduce.report makes them and keeps them in results/figures/.

@dataclass(frozen=True)
class Trace:
    """One closed-loop run as a figure draws it: the robots' poses and robot 0's value function per step."""

    codec: str
    poses: np.ndarray  # (T, N, 3) at the start of each step
    values: np.ndarray  # (T,) value function of robot 0 at the last iterate of each step
    goal_poses: np.ndarray  # (N, 3) where the formation should end
    info_received: float = 1.0  # share of the plans that arrived in their iteration
    repetition: int = 0  # the channel's seed: repetitions share the task, as the paper's did
    dt_s: float = DT_S

    @classmethod
    def of(cls, result, codec: str, repetition: int = 0) -> Trace:
        """Returns the trace of a dmpc.closed_loop.SimulationResult."""
        sc, out = result.scenario, result.outcomes
        return cls(codec, result.poses, result.values, desired_poses(sc.goal, sc.formation),
                   float(out.in_time.sum() / max(out.expected.sum(), 1)), repetition)

    @property
    def final_value(self) -> float:
        return float(self.values[-1])

    @property
    def times_s(self) -> np.ndarray:
        return np.arange(len(self.values)) * self.dt_s


def best_repetitions(traces: Sequence[Trace]) -> list[Trace]:
    """Returns each codec's repetition with the lowest final value (the paper depicts its best repetition)."""
    best: dict[str, Trace] = {}
    for t in traces:
        if t.codec not in best or t.final_value < best[t.codec].final_value:
            best[t.codec] = t
    return _in_codec_order(best.values())


def _in_codec_order(items: Iterable, key=lambda t: t.codec) -> list:
    def rank(item):
        base = key(item).removesuffix(VARIANT_SUFFIX)
        return (CODEC_ORDER.index(base) if base in CODEC_ORDER else len(CODEC_ORDER), key(item))
    return sorted(items, key=rank)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


VALUE_FLOOR = 1e-30  # a value function of exactly 0 on a log axis


def _panels(count: int, width_in: float, height_in: float = 4.6, width_ratios: Sequence[float] | None = None):
    fig, axes = _pyplot().subplots(1, count, figsize=(width_in, height_in), layout="constrained", squeeze=False,
                                   width_ratios=width_ratios)
    return fig, list(axes[0])


def _draw_heading_arrows(ax, poses: np.ndarray, color, span_m: float, count: int = 12, gid: str | None = None) -> None:
    """Draws `count` orientation arrows spaced evenly along one robot's path (T, 3), the last at its final pose, their
    opacity growing with time (spaced by time, they would pile up where the robot stands still)."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
    steps = np.unique(np.searchsorted(arc, np.linspace(0.0, arc[-1], count)).clip(0, len(poses) - 1))
    steps[-1] = len(poses) - 1
    length = 0.05 * span_m
    for t in steps:
        x, y, th = poses[t]
        ax.arrow(x, y, length * np.cos(th), length * np.sin(th), width=0.01 * span_m, head_width=0.03 * span_m,
                 head_length=0.025 * span_m, length_includes_head=True, facecolor=color, edgecolor="k", lw=0.5,
                 alpha=0.45 + 0.55 * t / max(len(poses) - 1, 1), gid=gid, zorder=4)  # over the paths


def _draw_paths(ax, trace: Trace, robots: Sequence[int] | None = None, arrows: bool = False, lw: float = 1.5,
                span_m: float = 1.0) -> None:
    style = codec_style(trace.codec)
    for i in robots if robots is not None else range(trace.poses.shape[1]):
        ax.plot(trace.poses[:, i, 0], trace.poses[:, i, 1], lw=lw, gid=trace.codec, **style)
        if arrows:
            _draw_heading_arrows(ax, trace.poses[:, i], style["color"], span_m, gid=trace.codec)


def _task_handles() -> list:
    from matplotlib.lines import Line2D

    return [Line2D([], [], ls="", marker="o", mfc="none", color="k", label="start"),
            Line2D([], [], ls="", marker="x", color="k", label="goal")]


def _draw_task(ax, trace: Trace, robots: Sequence[int] | None = None) -> None:
    """Draws the start (o) and goal (x) poses of the robots, in black: every codec's run starts from the same task."""
    robots = list(robots if robots is not None else range(trace.poses.shape[1]))
    ax.plot(trace.poses[0, robots, 0], trace.poses[0, robots, 1], "o", mfc="none", color="k", ms=7, label="start")
    ax.plot(trace.goal_poses[robots, 0], trace.goal_poses[robots, 1], "x", color="k", ms=8, label="goal")
    ax.set_xlabel("x in m")
    ax.set_ylabel("y in m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def _span_m(traces: Sequence[Trace], robots: Sequence[int] | None = None) -> float:
    xy = np.concatenate([t.poses[:, robots if robots is not None else slice(None), :2].reshape(-1, 2) for t in traces])
    return float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1.0))


def _draw_value(ax, trace: Trace, lw: float = 1.4, alpha: float = 1.0, marks: tuple[int, int] | None = None) -> None:
    """Draws robot 0's value function over time; `marks` (first, every): the codec's marker on every `every`-th step
    from `first`, so that traces on top of each other stay apart."""
    extra = {} if marks is None else {"marker": codec_marker(trace.codec), "markevery": marks, "ms": 6,
                                      "mec": "white", "mew": 0.5}
    ax.semilogy(trace.times_s, np.maximum(trace.values, VALUE_FLOOR), lw=lw, alpha=alpha, gid=trace.codec,
                **codec_style(trace.codec), **extra)


def _value_axes(ax, title: str) -> None:
    ax.set_xlabel("t in s")
    ax.set_ylabel("value function of robot 0")
    ax.set_title(title)
    ax.grid(True, which="major", alpha=0.3)


def _codec_handles(codecs: Iterable[str], labels: dict[str, str] | None = None, markers: bool = False) -> list:
    from matplotlib.lines import Line2D

    return [Line2D([], [], lw=2, marker=codec_marker(c) if markers else "", label=(labels or {}).get(c, c),
                   **codec_style(c)) for c in _in_codec_order(dict.fromkeys(codecs), key=lambda c: c)]


def _paper_handles(line: bool = True, bound: bool = False, point: bool = False) -> list:
    """Returns the legend entries of the paper's numbers, in the STYLE_KEY colour (each drawn in its codec's)."""
    from matplotlib.lines import Line2D

    handles = []
    if line:
        handles.append(Line2D([], [], ls=":", marker=".", color=STYLE_KEY, label="the paper's"))
    if point:
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", ms=9, mew=1.5, color=STYLE_KEY,
                              label="the paper's (all N)"))
    if bound:
        handles.append(Line2D([], [], ls="None", marker=BOUND_MARKER, ms=14, mew=1.4, mfc="none", color=STYLE_KEY,
                              label=f"the paper's <{PAPER_BOUND:g} (an upper bound)"))
    return handles


def _legend(fig, codecs: Iterable[str], labels: dict[str, str] | None = None, task: bool = False, ncol: int = 4,
            paper: bool = False, markers: bool = False, extra: Sequence = ()):
    """Adds the figure's one legend below its panels: a line per codec (its colour and style, its marker with
    `markers`), then the task's marks (`task`), the style of the paper's numbers (`paper`) and `extra` handles."""
    handles = _codec_handles(codecs, labels, markers) + (_task_handles() if task else [])
    handles += (_paper_handles() if paper else []) + list(extra)
    fig.legend(handles=handles, loc="outside lower center", ncol=min(ncol, len(handles)), fontsize=8, frameon=False)


def _draw_floors(ax, traces: Sequence[Trace], after_s: float) -> None:
    """Draws each run's value function after `after_s`, one column per codec: its median (the codec's marker) and
    its 10..90 % range (a bar), so that floors drawn on top of each other over time stand apart."""
    for k, t in enumerate(traces):
        tail = np.maximum(t.values[t.times_s >= after_s], VALUE_FLOOR)
        lo, median, hi = np.percentile(tail, [10, 50, 90])
        colour = codec_style(t.codec)["color"]
        ax.plot([k, k], [lo, hi], color=colour, lw=7, alpha=0.6, solid_capstyle="butt", gid=t.codec)
        ax.plot([k], [median], ls="None", marker=codec_marker(t.codec), ms=8, mec="white", color=colour, gid=t.codec)
    ax.set_xticks(range(len(traces)), [t.codec for t in traces], rotation=90, fontsize=8)
    ax.set_xlim(-0.7, len(traces) - 0.3)
    ax.tick_params(labelleft=False)
    ax.set_title(f"after {after_s:.0f} s: median,\n10..90 %", fontsize=9)
    ax.grid(True, which="major", axis="y", alpha=0.3)


def example_task_figure(traces: Sequence[Trace], paths: Sequence[str] = ("none", "shred", "lstm-ffl")):
    """Returns the paper's figure of an example task: the paths of the `paths` codecs' runs, with orientation
    arrows (opacity growing with time) on the first (left), every run's value function of robot 0 with the codec's
    marker (middle), and beside it, on the same axis, each run's value over its second half (median and 10..90 %:
    the learned codecs' floors lie on top of each other over time). Each panel's legend names what it draws."""
    fig, (ax, axv, axf) = _panels(3, 14.0, 5.4, width_ratios=(1.0, 1.25, 0.4))
    by_codec = {t.codec: t for t in traces}
    shown = [by_codec[c] for c in paths if c in by_codec]
    span = _span_m(shown or traces)
    for k, t in enumerate(shown):  # the first underneath and widest, so the ones on top stay visible
        _draw_paths(ax, t, arrows=k == 0, lw=3.0 - 0.8 * k, span_m=span)
    _draw_task(ax, traces[0])
    n = traces[0].poses.shape[1]
    ax.set_title(f"N = {n}: paths; arrows: orientation of {shown[0].codec if shown else ''}")
    ax.legend(handles=_codec_handles(t.codec for t in shown) + _task_handles(), loc="best", fontsize=8)
    ordered = _in_codec_order(traces)
    every = max(len(ordered[0].values) // 8, 1)
    for k, t in enumerate(ordered):  # the marks of one codec between those of the others
        _draw_value(axv, t, lw=1.1, marks=(every // 2 + k * every // len(ordered), every))
    _value_axes(axv, "value function, every codec")
    axv.legend(handles=_codec_handles([t.codec for t in ordered], markers=True), loc="upper right", ncol=2,
               fontsize=8)
    axf.sharey(axv)  # the limits; the scale too:
    axf.set_yscale("log")
    _draw_floors(axf, ordered, float(ordered[0].times_s[-1]) / 2)
    return fig


def horizon_means(cells: Iterable[tuple[str, int, int, int, float]], agents: Iterable[int] = (2, 3, 4)
                  ) -> dict[tuple[str, int], float]:
    """Returns {(codec, H): mean final value} pooled over the runs of the formation sizes `agents`, from table
    cells (codec, H, N, runs, mean), i.e. the run-weighted mean of the cells' means."""
    sums: dict[tuple[str, int], list[float]] = {}
    keep = set(agents)
    for codec, h, n, runs, mean in cells:
        if n in keep and runs:
            acc = sums.setdefault((codec, int(h)), [0.0, 0.0])
            acc[0] += runs * float(mean)
            acc[1] += runs
    return {k: total / runs for k, (total, runs) in sums.items()}


def mean_cost_over_h_figure(means: dict[tuple[str, int], float],
                            paper: dict[tuple[str, int], float | None] | None = None):
    """Returns the paper's figure of the mean final value per codec over H (lines across H, a codec with one H a
    mark), ours solid with the codec's marker, the paper's thin and dotted in the same colour; a paper value of None
    (its "<1e-16") is drawn as an upper bound, a caret hanging down from 1e-16, and breaks the paper's line."""
    fig, (ax,) = _panels(1, 9.0, 5.2)
    paper = paper or {}
    codecs = _in_codec_order(dict.fromkeys(c for c, _ in means), key=lambda c: c)
    for c in codecs:
        hs = sorted(h for k, h in means if k == c)
        ax.semilogy(hs, [max(means[(c, h)], VALUE_FLOOR) for h in hs], marker=codec_marker(c), ms=5, gid=c,
                    **codec_style(c))
        ph = sorted(h for k, h in paper if k == c)
        if ph:
            ax.semilogy(ph, [np.nan if paper[(c, h)] is None else paper[(c, h)] for h in ph], ls=":", lw=1.2,
                        marker=".", color=codec_style(c)["color"], alpha=0.9, gid=c)
        bounds = [h for h in ph if paper[(c, h)] is None]
        if bounds:
            ax.semilogy(bounds, [PAPER_BOUND] * len(bounds), **_bound_style(c))
    hs = sorted({h for _, h in means} | {h for _, h in paper})
    ax.set_xticks(hs)
    ax.set_xlabel("H")
    ax.set_ylabel("mean value function at T_end (N = 2..4)")
    ax.grid(True, which="major", alpha=0.3)
    bound = any(v is None for v in paper.values())
    _legend(fig, codecs, ncol=6, markers=True, extra=_paper_handles(bound=bound) if paper else ())
    return fig


def _received(traces: Sequence[Trace]) -> dict[str, str]:
    """Returns legend labels naming each codec's share of plans received, over its repetitions."""
    out: dict[str, list[float]] = {}
    for t in traces:
        out.setdefault(t.codec, []).append(100 * t.info_received)
    return {c: f"{c} ({', '.join(f'{v:.0f}' for v in vs)} % received)" for c, vs in out.items()}


def parking_figure(traces: Sequence[Trace], title: str = ""):
    """Returns the paper's figure of a parallel-parking task: each codec's paths, orientation arrows on the first
    codec's (left), and robot 0's value function (right); of several repetitions, each codec's best."""
    fig, (ax, axv) = _panels(2, 11.5)
    best = best_repetitions(traces)
    span = _span_m(best)
    for k, t in enumerate(best):
        _draw_paths(ax, t, arrows=k == 0, lw=2.6 - 0.6 * k, span_m=span)
        _draw_value(axv, t)
    _draw_task(ax, best[0])
    ax.set_title(f"N = {best[0].poses.shape[1]} parallel parking{title}")
    _value_axes(axv, "value function")
    _legend(fig, [t.codec for t in best], _received(best), task=True, ncol=5)
    return fig


def value_panels_figure(panels: dict[str, Sequence[Trace]]):
    """Returns a figure of value functions over time, one panel per experiment (title: its traces), each codec's
    best repetition; the legend names the share of plans each codec's run received in each panel."""
    fig, axes = _panels(len(panels), 5.6 * len(panels))
    codecs = []
    for ax, (title, traces) in zip(axes, panels.items(), strict=True):
        best = best_repetitions(traces)
        for t in best:
            _draw_value(ax, t)
            codecs.append(t.codec)
        received = ", ".join(f"{t.codec} {100 * t.info_received:.0f} %" for t in best)
        _value_axes(ax, f"{title}\nreceived: {received}")
        ax.title.set_fontsize(9)
    _legend(fig, codecs, ncol=6)
    return fig


def one_robot_figure(traces: Sequence[Trace], robot: int = 0, title: str = ""):
    """Returns the paper's H = 25 figure: robot `robot`'s path in each codec's best repetition (left), and robot
    0's value function in every repetition (right)."""
    fig, (ax, axv) = _panels(2, 11.5)
    best = best_repetitions(traces)
    span = _span_m(best, [robot])
    for k, t in enumerate(best):
        _draw_paths(ax, t, robots=[robot], arrows=k == 0, lw=2.6 - 0.6 * k, span_m=span)
    _draw_task(ax, best[0], [robot])
    ax.set_title(f"robot {robot} of N = {best[0].poses.shape[1]}{title}")
    for t in _in_codec_order(traces):
        _draw_value(axv, t, lw=1.1, alpha=0.85)
    reps = {c: sum(t.codec == c for t in traces) for c in dict.fromkeys(t.codec for t in traces)}
    _value_axes(axv, f"value function, every repetition ({max(reps.values())} per codec)")
    _legend(fig, reps, _received(traces), task=True, ncol=4)
    return fig




# The table figures of `dmpc reproduce` (tools.reproduce.main writes the tables): each takes the rows of its table,
# as main.report makes them or as tools.reproduce.report reads them back from docs/RESULTS.md.

PAPER_CODECS = CODEC_ORDER[:7]  # the paper's own: none, SHRED, its four variable-horizon codecs and the AE


def _families(codecs: Iterable[str]) -> list[tuple[str, list[str]]]:
    """Returns the panels of a table figure: the paper's codecs, the scale-equivariant variants and the baselines
    (those present), none in each as the reference."""
    codecs = _in_codec_order(dict.fromkeys(codecs), key=lambda c: c)
    variants = [c for c in codecs if c.endswith(VARIANT_SUFFIX) and c not in CODEC_ORDER]
    paper = [c for c in codecs if c in PAPER_CODECS]
    rest = [c for c in codecs if c not in paper and c not in variants]
    ref = ["none"] if "none" in codecs else []
    panels = [(title, ref + [c for c in cs if c != "none"] if k else cs) for k, (title, cs) in enumerate(
        (("the paper's codecs", paper), ("their scale-equivariant variants (issue 14)", variants),
         ("baselines", rest))) if [c for c in cs if c != "none"]]
    return panels or ([("no codec: the reference alone", ref)] if ref else [])  # `--codecs none` draws a panel too


def _number(cell) -> float | None:
    """Returns a table cell as a number, None for the paper's "<1e-16", NaN for an empty cell."""
    if isinstance(cell, int | float):
        return float(cell)
    text = str(cell).strip()
    if text.startswith("<"):
        return None
    try:
        return float(text)
    except ValueError:
        return float("nan")


def value_figure(name: str, rows: list[list]):
    """Returns the figure of a value-function table, a panel per family of codecs (`_families`): the mean final
    value per codec over N with the pooled mean at "all N" beside the paper's (table-h20), or the mean over N at
    each H beside the paper's dotted line (table-horizons); the paper's "<1e-16" as an upper bound."""
    h20 = name == "table-h20"
    families = _families(r[0] for r in rows)
    fig, axes = _panels(len(families), 5.4 * len(families), 5.0)
    xs = sorted({r[2] for r in rows if r[2] != "all"}) if h20 else sorted({r[1] for r in rows})
    at_all = max(xs) + 1 if xs else 0  # table-h20's pooled column, right of the N
    bound = drawn = False  # the paper's bounds, and its values, drawn anywhere
    for k, (ax, (title, codecs)) in enumerate(zip(axes, families, strict=True)):
        for c in codecs:
            style, marker = codec_style(c), codec_marker(c)
            mine = [r for r in rows if r[0] == c]
            pooled = {r[1]: r for r in mine if r[2] == "all"}
            if k and c == "none":  # ours only, as the reference: the paper's none belongs to its codecs' panel
                pooled = {h: r[:7] for h, r in pooled.items()}
            if h20:
                ys = [next((r[4] for r in mine if r[2] == x), np.nan) for x in xs]
                ax.semilogy(xs, np.maximum(np.asarray(ys, float), VALUE_FLOOR), marker=marker, gid=c, **style)
                for r in pooled.values():
                    ax.semilogy([at_all], [max(r[4], VALUE_FLOOR)], ls="None", marker=marker, gid=c,
                                color=style["color"])
                    theirs = _number(r[7]) if len(r) > 7 else np.nan
                    if theirs is not None and np.isfinite(theirs):
                        ax.semilogy([at_all], [theirs], ls="None", marker="o", mfc="none", ms=9, mew=1.5, gid=c,
                                    color=style["color"])
                        drawn = True
            else:
                ys = [pooled[x][4] if x in pooled else np.nan for x in xs]
                ax.semilogy(xs, np.maximum(np.asarray(ys, float), VALUE_FLOOR), marker=marker, gid=c, **style)
                theirs = [_number(pooled[x][7]) if x in pooled and len(pooled[x]) > 7 else np.nan for x in xs]
                if any(v is not None and np.isfinite(v) for v in theirs):
                    drawn = True
                    ax.semilogy(xs, [np.nan if v is None else v for v in theirs], ls=":", lw=1.2, marker=".", gid=c,
                                color=style["color"], alpha=0.9)
                bounds = [x for x, v in zip(xs, theirs, strict=True) if v is None]
                if bounds:
                    ax.semilogy(bounds, [PAPER_BOUND] * len(bounds), **_bound_style(c))
                    bound = True
        if h20:
            ax.axvline(at_all - 0.5, color="gray", lw=0.6, alpha=0.6)
            ax.set_xticks([*xs, at_all], [*map(str, xs), "all N"])
        else:
            ax.set_xticks(xs)
        ax.set_xlabel("N" if h20 else "H")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel("mean value function at T_end" + ("" if h20 else " (over N = 2..4)"))
    paper = _paper_handles(line=drawn and not h20, point=drawn and h20, bound=bound)
    _legend(fig, [r[0] for r in rows], ncol=3 * len(families), markers=True, extra=paper)
    return fig


def _cdf(ax, values: Sequence[float], **style) -> None:
    ys = np.sort(np.asarray(values, float))
    ax.step(ys, np.arange(1, len(ys) + 1) / len(ys), where="post", **style)


def cdf_figure(by_codec: dict[tuple[str, int], list[float]]):
    """Returns the cdf-y figure: the CDF of the y-error at H = 20 for every codec (top), and below it a panel per
    variable-horizon codec with its CDF at every H (a colour per H): the paper's codecs in the middle row, their
    scale-equivariant variants (dashed) in the bottom row when there are records of them."""
    from matplotlib.lines import Line2D

    at20 = {c: ys for (c, h), ys in by_codec.items() if h == 20}
    variable = {c for c, h in by_codec if h != 20}
    bases = _in_codec_order({c.removesuffix(VARIANT_SUFFIX) for c in variable}, key=lambda c: c)
    rows = [[b for b in bases if b in variable]] + [[b + VARIANT_SUFFIX for b in bases if b + VARIANT_SUFFIX in variable]]
    rows = [r for r in rows if r]
    hs = sorted({h for c, h in by_codec if c in variable})
    colours = [colormaps["plasma"](v) for v in np.linspace(0.0, 0.85, len(hs))]
    cols = max([len(r) for r in rows] + [1])
    fig = _pyplot().figure(figsize=(max(12.0, 3.6 * cols + 2.0), 4.6 + 3.6 * len(rows)), layout="constrained")
    grid = fig.add_gridspec(1 + len(rows), cols, height_ratios=[1.3] + [1.0] * len(rows))
    top = fig.add_subplot(grid[0, :])
    for c in _in_codec_order(at20, key=lambda c: c):
        _cdf(top, at20[c], label=c, gid=c, **codec_style(c))
    top.set_title("H = 20, every codec")
    panels = [top]
    for k, codecs in enumerate(rows):
        for j, codec in enumerate(codecs):
            ax = fig.add_subplot(grid[1 + k, j])
            for h, colour in zip(hs, colours, strict=True):
                if (codec, h) in by_codec:
                    _cdf(ax, by_codec[(codec, h)], color=colour, linestyle=codec_style(codec)["linestyle"], lw=1.2)
            ax.set_title(f"{codec}, every H", fontsize=9)
            panels.append(ax)
    for ax in panels:
        ax.set_xscale("log")
        ax.set_xlabel("y-error at 300 s in m")
        ax.set_ylabel("empirical CDF")
        ax.set_ylim(0.0, 1.02)
        ax.grid(True, which="major", alpha=0.3)
    if at20:
        fig.legend(handles=top.get_legend_handles_labels()[0], loc="outside right upper", fontsize=8, frameon=False,
                   title="H = 20", title_fontsize=8)
    if rows:
        handles = [Line2D([], [], color=colour, lw=2, label=f"H = {h}") for h, colour in zip(hs, colours, strict=True)]
        if len(rows) > 1:
            handles += [Line2D([], [], color=STYLE_KEY, ls="-", label="the paper's codec"),
                        Line2D([], [], color=STYLE_KEY, ls="--", label=f"its {VARIANT_SUFFIX} variant")]
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    return fig


def channel_figure(rows: list[list]):
    """Returns the table-channel figure: info received per configuration, ours as bars, the paper's as black marks
    with their value written beside them (the paper's 0 % would hide on the axis otherwise)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    fig, (ax,) = _panels(1, max(9.0, 0.8 * len(rows)), 5.0)
    bars = ax.bar(range(len(rows)), [float(r[6]) for r in rows], color=[codec_style(r[0])["color"] for r in rows])
    for bar, r in zip(bars, rows, strict=True):
        bar.set_gid(r[0])
    theirs = [_number(r[7]) for r in rows]
    ax.scatter(range(len(rows)), [np.nan if v is None else v for v in theirs], color="k", marker="_", s=500,
               linewidths=2.5, zorder=3)
    for k, v in enumerate(theirs):
        if v is not None and np.isfinite(v):
            above = v < 90
            ax.annotate(f"{v:.2f} %", (k, v), xytext=(0, 5 if above else -5), textcoords="offset points",
                        ha="center", va="bottom" if above else "top", fontsize=7,
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.85})
    ax.set_xticks(range(len(rows)), [r[0] for r in rows], fontsize=7)  # the codec under its bar, the case below
    cases: dict[tuple, list[int]] = {}
    for k, r in enumerate(rows):
        cases.setdefault((r[1], r[2], r[3]), []).append(k)
    for (n, h, p), ks in cases.items():
        ax.annotate(f"N={n}, H={h}, p_bar={p}", (np.mean(ks), 0), xytext=(0, -20), textcoords="offset points",
                    xycoords=("data", "axes fraction"), ha="center", va="top", fontsize=8)
        if ks[0]:
            ax.axvline(ks[0] - 0.5, color="gray", lw=0.6, alpha=0.6)
    ax.set_ylabel("info received in %")
    ax.set_ylim(-4.0, 104.0)  # the paper's 0 % marks clear of the axis
    handles = [Patch(color=codec_style(c)["color"], label=c) for c in dict.fromkeys(r[0] for r in rows)]
    handles.append(Line2D([], [], color="k", marker="_", ls="", markersize=14, markeredgewidth=2.5,
                          label="the paper's (Pis, Wi-Fi)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    return fig
