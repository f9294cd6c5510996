"""The reproduce figures: the paper's figures of single runs, and the look every `dmpc reproduce` figure shares.

    dmpc reproduce figures      # runs what the paper's figures need, writes them to docs/figures/paper/

`codec_style(name)` is the one place a codec gets its colour: every figure of `dmpc reproduce` draws a
codec in the same colour. An improved variant of a paper codec (a name with a `-s` suffix, issue 14)
shares its colour, dashed. The figure functions below take runs (`Trace`) or table cells and return a
matplotlib Figure; they run nothing and write nothing (tools.reproduce.report runs and saves them), so
tests build them from synthetic runs. Every artist drawn for a codec carries the codec's name as its gid.
`figure_defects(fig)` reads matplotlib's own extents (not pixels) and returns what a reader would trip
over: a legend that leaves its axes or the canvas or covers a panel, text off the canvas, tick labels that
overlap, a codec in two colours, two codecs in one colour. `dmpc reproduce` logs every defect it finds;
tests/test_figures.py asserts there are none.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib import colormaps

from dmpc.formation import DT_S, desired_poses
from dmpc.onnx_codec import SCALED_SUFFIX

# The codecs of dmpc.codec.codec_names(), in a fixed order: tab20's ten dark shades, black for the eleventh (tab20's
# light blue is hard to tell from none's blue), then tab20's light shades for codecs not named here.
CODEC_ORDER = ("none", "shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh", "ae", "dct10", "pca10", "f16", "f32")
_PALETTE = ([colormaps["tab20"](i) for i in range(0, 20, 2)] + [(0.0, 0.0, 0.0, 1.0)]
            + [colormaps["tab20"](i) for i in range(1, 20, 2)])
VARIANT_SUFFIX = SCALED_SUFFIX  # an improved variant draws dashed in its paper codec's colour


def codec_style(name: str) -> dict:
    """Returns the matplotlib style (color, linestyle) of a codec, the same in every figure."""
    base = name.removesuffix(VARIANT_SUFFIX)
    if base in CODEC_ORDER:
        color = _PALETTE[CODEC_ORDER.index(base)]
    else:  # an unknown codec still gets a stable colour of its own, after the known ones
        color = _PALETTE[len(CODEC_ORDER) + sum(map(ord, base)) % (len(_PALETTE) - len(CODEC_ORDER))]
    return {"color": color, "linestyle": "--" if name.endswith(VARIANT_SUFFIX) and base != name else "-"}


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def _inside(inner, outer, slack: float = 1.0) -> bool:
    return (inner.x0 >= outer.x0 - slack and inner.x1 <= outer.x1 + slack and inner.y0 >= outer.y0 - slack
            and inner.y1 <= outer.y1 + slack)


def _codec_of(label: str) -> str | None:
    """Returns the codec a legend label or gid names ("shred", "shred-s", "shred, 3 repetitions"), or None."""
    head = label.split(",")[0].split(" (")[0].strip()
    return head if head.removesuffix(VARIANT_SUFFIX) in CODEC_ORDER else None


def _colour_of(artist) -> tuple | None:
    get = getattr(artist, "get_color", None) or getattr(artist, "get_facecolor", None)
    if get is None:
        return None
    return tuple(round(float(c), 3) for c in _rgba(get())[:3])


def _colour_defects(pairs: Iterable[tuple[str, tuple]]) -> list[str]:
    """Returns the defects of (codec, rgb) pairs: a codec in two colours, or two codecs (not variants) in one."""
    defects, by_codec, by_colour = [], {}, {}
    for codec, rgb in pairs:
        if by_codec.setdefault(codec, rgb) != rgb:
            defects.append(f"{codec} is drawn in two colours")
        base = codec.removesuffix(VARIANT_SUFFIX)
        if by_colour.setdefault(rgb, base) != base:
            defects.append(f"{by_colour[rgb]} and {base} share a colour")
    return sorted(set(defects))


def figure_defects(fig) -> list[str]:
    """Returns what is wrong with a drawn figure: a legend outside its axes (an axes legend) or off the canvas or
    over a panel (a figure legend), text off the canvas, overlapping tick labels, and codecs whose legend entries
    or artists (gid = codec name) do not have one colour each."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    defects, pairs = [], []
    panels = [(ax, ax.get_window_extent(renderer)) for ax in fig.axes]

    def legend_pairs(legend) -> None:
        for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
            codec = _codec_of(text.get_text())
            if codec and handle is not None and _colour_of(handle) is not None:
                pairs.append((codec, _colour_of(handle)))

    for ax, box in panels:
        name = ax.get_title() or "axes"
        legend = ax.get_legend()
        if legend is not None:
            if not _inside(legend.get_window_extent(renderer), box):
                defects.append(f"{name}: the legend leaves its axes")
            legend_pairs(legend)
        for artist in [*ax.lines, *ax.collections, *ax.patches]:
            codec = _codec_of(artist.get_gid() or "")
            if codec and _colour_of(artist) is not None:
                pairs.append((codec, _colour_of(artist)))
        texts = [ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label, *ax.texts]
        for axis_name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            scale = axis.get_transform()  # log axes compare in decades
            lo, hi = sorted(np.ravel(scale.transform(np.asarray(axis.get_view_interval(), float)[:, None])))
            locs = np.ravel(scale.transform(np.asarray(axis.get_majorticklocs(), float)[:, None]))
            slack = (hi - lo) * 1e-9
            labels = [t for t, at in zip(axis.get_majorticklabels(), locs, strict=False)
                      if t.get_visible() and t.get_text() and lo - slack <= at <= hi + slack]  # the ones drawn
            texts += labels
            boxes = [t.get_window_extent(renderer) for t in labels]
            for i in range(len(boxes) - 1):
                if _overlaps(boxes[i], boxes[i + 1]):
                    defects.append(f"{name}: {axis_name} tick labels {labels[i].get_text()!r} and "
                                   f"{labels[i + 1].get_text()!r} overlap")
        for text in texts:
            if text.get_visible() and text.get_text() and not _inside(text.get_window_extent(renderer), canvas):
                defects.append(f"{name}: the text {text.get_text()[:40]!r} leaves the canvas")
    for legend in fig.legends:
        lbox = legend.get_window_extent(renderer)
        if not _inside(lbox, canvas):
            defects.append("the figure legend leaves the canvas")
        for ax, _ in panels:
            if _overlaps(lbox, ax.get_tightbbox(renderer)):
                defects.append(f"the figure legend covers the panel {ax.get_title() or 'axes'!r}")
        legend_pairs(legend)
    return defects + _colour_defects(pairs)


def _rgba(color) -> tuple:
    from matplotlib.colors import to_rgba

    if hasattr(color, "ndim") and getattr(color, "ndim", 0) == 2:  # a collection's array of colours
        color = color[0]
    return to_rgba(color)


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


def _panels(count: int, width_in: float, height_in: float = 4.6):
    fig, axes = _pyplot().subplots(1, count, figsize=(width_in, height_in), layout="constrained", squeeze=False)
    return fig, list(axes[0])


def _draw_paths(ax, trace: Trace, robots: Sequence[int] | None = None, arrows: bool = False, lw: float = 1.5,
                span_m: float = 1.0) -> None:
    from tools.plots import draw_pose_arrows

    style = codec_style(trace.codec)
    for i in robots if robots is not None else range(trace.poses.shape[1]):
        ax.plot(trace.poses[:, i, 0], trace.poses[:, i, 1], lw=lw, gid=trace.codec, **style)
        if arrows:
            draw_pose_arrows(ax, trace.poses[:, i], style["color"], span_m, gid=trace.codec, zorder=4)  # over paths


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


def _draw_value(ax, trace: Trace, lw: float = 1.4, alpha: float = 1.0) -> None:
    ax.semilogy(trace.times_s, np.maximum(trace.values, VALUE_FLOOR), lw=lw, alpha=alpha, gid=trace.codec,
                **codec_style(trace.codec))


def _value_axes(ax, title: str) -> None:
    ax.set_xlabel("t in s")
    ax.set_ylabel("value function of robot 0")
    ax.set_title(title)
    ax.grid(True, which="major", alpha=0.3)


def _legend(fig, codecs: Iterable[str], labels: dict[str, str] | None = None, task: bool = False, ncol: int = 4,
            paper: bool = False, marker: str = ""):
    """Adds the figure's one legend below its panels: a line per codec (its colour and style), then the task's marks
    (`task`) or the style of the paper's numbers (`paper`)."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], lw=2, marker=marker, label=(labels or {}).get(c, c), **codec_style(c)) for c in _in_codec_order(
        dict.fromkeys(codecs), key=lambda c: c)]
    if task:
        handles += [Line2D([], [], ls="", marker="o", mfc="none", color="k", label="start"),
                    Line2D([], [], ls="", marker="x", color="k", label="goal")]
    if paper:
        handles.append(Line2D([], [], ls=":", marker=".", color="gray", label="the paper's"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(ncol, len(handles)), fontsize=8, frameon=False)


def example_task_figure(traces: Sequence[Trace], paths: Sequence[str] = ("none", "shred", "lstm-ffl")):
    """Returns the paper's figure of an example task: the paths of the `paths` codecs' runs, with orientation
    arrows (opacity growing with time) on the first (left), and every run's value function of robot 0 (right)."""
    fig, (ax, axv) = _panels(2, 11.5)
    by_codec = {t.codec: t for t in traces}
    shown = [by_codec[c] for c in paths if c in by_codec]
    span = _span_m(shown or traces)
    for k, t in enumerate(shown):  # the first underneath and widest, so the ones on top stay visible
        _draw_paths(ax, t, arrows=k == 0, lw=3.0 - 0.8 * k, span_m=span)
    _draw_task(ax, traces[0])
    n = traces[0].poses.shape[1]
    ax.set_title(f"N = {n}: paths of {', '.join(t.codec for t in shown)}; arrows: {shown[0].codec if shown else ''}")
    for t in _in_codec_order(traces):
        _draw_value(axv, t)
    _value_axes(axv, "value function, every codec")
    _legend(fig, [t.codec for t in traces], task=True, ncol=9)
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


def mean_cost_over_h_figure(means: dict[tuple[str, int], float], paper: dict[tuple[str, int], float] | None = None):
    """Returns the paper's figure of the mean final value per codec over H (lines across H, a codec with one H a
    mark), ours solid with marks, the paper's thin and dotted in the same colour."""
    fig, (ax,) = _panels(1, 9.0, 5.0)
    codecs = _in_codec_order(dict.fromkeys(c for c, _ in means), key=lambda c: c)
    for c in codecs:
        hs = sorted(h for k, h in means if k == c)
        ax.semilogy(hs, [max(means[(c, h)], VALUE_FLOOR) for h in hs], marker="o", ms=5, gid=c, **codec_style(c))
        ph = sorted(h for k, h in (paper or {}) if k == c)
        if ph:
            ax.semilogy(ph, [paper[(c, h)] for h in ph], ls=":", lw=1.2, marker=".", color=codec_style(c)["color"],
                        alpha=0.9, gid=c)
    hs = sorted({h for _, h in means} | {h for _, h in (paper or {})})
    ax.set_xticks(hs)
    ax.set_xlabel("H")
    ax.set_ylabel("mean value function at T_end (N = 2..4)")
    ax.grid(True, which="major", alpha=0.3)
    _legend(fig, codecs, ncol=6, paper=bool(paper), marker="o")  # a mark: a codec of one H has no line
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


