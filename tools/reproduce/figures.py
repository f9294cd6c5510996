"""The reproduce figures: the paper's figures of single runs, the table figures, and the look they share.

    dmpc reproduce figures      # runs what the paper's figures need, writes them to docs/figures/paper/

`codec_style(name)` is the one place a codec gets its colour: every figure of `dmpc reproduce` draws a
codec in the same colour (and, where a figure marks points, `codec_marker(name)`'s marker). An improved
variant of a paper codec (a name with a `-s` suffix, issue 14) shares its colour, dashed. The figure
functions below take runs (`Trace`) or table rows and return a matplotlib Figure; they run nothing and
write nothing (tools.reproduce.report runs and saves them), so tests build them from synthetic runs.
Every artist drawn for a codec carries the codec's name as its gid; an upper bound (the paper's "<1e-16")
carries "<codec> (upper bound)" and is drawn as a downward caret, never as a point on a line.
`figure_defects(fig)` reads matplotlib's own extents (not pixels) and returns what a reader would trip
over: a legend that leaves its axes or the canvas or covers a panel, a legend entry drawn nowhere in its
panel, text off the canvas, tick labels that overlap, an axis running far beyond its data or a share
beyond 0..1 (0..100 %), an upper bound drawn as a value, a codec in two colours, two codecs in one colour.
`dmpc reproduce` logs every defect it finds; tests/test_figures.py asserts there are none.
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


# A marker per codec of CODEC_ORDER (a variant shares its paper codec's), for figures whose lines overlap; none of
# them points down, which is kept for upper bounds.
_MARKERS = ("o", "s", "^", "D", "P", "X", "*", "<", ">", "h", "p")


def codec_marker(name: str) -> str:
    """Returns the marker of a codec, the same in every figure that marks points."""
    base = name.removesuffix(VARIANT_SUFFIX)
    return _MARKERS[CODEC_ORDER.index(base) % len(_MARKERS)] if base in CODEC_ORDER else "d"


PAPER_BOUND = 1e-16  # the paper prints "<1e-16" for values below this: an upper bound, never a value
BOUND_GID = " (upper bound)"  # the gid suffix of an artist that draws upper bounds: "none (upper bound)"

def _bound_marker():
    """Returns the mark of an upper bound: a bar at the bound with an arrow hanging down from it ("below this")."""
    from matplotlib.path import Path

    move, line = Path.MOVETO, Path.LINETO
    return Path([(-1.0, 0.0), (1.0, 0.0), (0.0, 0.0), (0.0, -2.0), (-0.6, -1.3), (0.0, -2.0), (0.6, -1.3)],
                [move, line, move, line, move, line, line])


BOUND_MARKER = _bound_marker()
STYLE_KEY = "gray"  # a legend entry in this colour stands for a line style, drawn in each codec's own colour
EMPTY_SHARE = 0.25  # an axis whose view leaves more than this share of its data's extent empty at one end


def _bound_style(codec: str) -> dict:
    return {"ls": "None", "marker": BOUND_MARKER, "ms": 20, "mew": 1.8, "mfc": "none",
            "color": codec_style(codec)["color"], "gid": codec + BOUND_GID}


def _points_down(marker) -> bool:
    return marker is BOUND_MARKER or (isinstance(marker, str | int) and marker in ("v", 7, 11))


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


def _marker_key(marker):
    """Returns a marker as something to compare: a path marker (a legend copies it) by its vertices."""
    if hasattr(marker, "vertices"):
        return tuple(map(tuple, np.round(marker.vertices, 6)))
    return None if marker in ("None", "none", "", " ", None) else marker


def _line_look(line) -> tuple:
    """Returns what tells a line apart in a legend: its dash pattern (None for no line) and its marker."""
    ls = line.get_linestyle()
    return (None if ls in ("None", "none", "", " ") else str(getattr(line, "_unscaled_dash_pattern", ls)),
            _marker_key(line.get_marker()))


def _draws(handle, artists) -> bool:
    """Returns whether one of the artists looks like a legend handle: its colour (any colour for a STYLE_KEY
    entry) and, for a line, its dashes and its marker."""
    from matplotlib.colors import to_rgb
    from matplotlib.lines import Line2D

    colour = _colour_of(handle)
    any_colour = colour == tuple(round(c, 3) for c in to_rgb(STYLE_KEY))
    for artist in artists:
        if not any_colour and _colour_of(artist) != colour:
            continue
        if not isinstance(handle, Line2D):
            return True
        if isinstance(artist, Line2D):
            dashes, marker = _line_look(handle)
            got = _line_look(artist)
            if (dashes is None or got[0] == dashes) and (marker is None or got[1] == marker):
                return True
        elif _line_look(handle)[0] is None:  # a marker only: a scatter of that colour draws it
            return True
    return False


def _legend_defects(legend, where: str, artists) -> list[str]:
    """Returns the entries of a legend that nothing among `artists` (its panel's, or the figure's) draws."""
    return [f"{where}: the legend entry {text.get_text()!r} is drawn nowhere in its panel"
            for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True)
            if handle is not None and text.get_text() and not _draws(handle, artists)]


def _data_artists(ax) -> list:
    return [a for a in [*ax.lines, *ax.collections, *ax.patches] if a.get_visible()]


def _data_box(ax, renderer):
    """Returns the extent of what an axes draws in data coordinates (lines, marks, bars, arrows), in axes
    fractions (x0, x1, y0, y1), or None; artists placed in axes coordinates (axvline) do not count."""
    to_axes = ax.transAxes.inverted()
    boxes = []
    for a in _data_artists(ax):
        if getattr(a, "get_data_transform", a.get_transform)() == ax.transData:  # a patch's own transform is not
            box = a.get_window_extent(renderer)
        elif hasattr(a, "get_offsets") and a.get_offset_transform() == ax.transData and len(a.get_offsets()):
            box = a.get_datalim(ax.transData).transformed(ax.transData)
        else:
            continue
        if np.all(np.isfinite(box.get_points())):
            boxes.append(to_axes.transform(box.get_points()))
    if not boxes:
        return None
    pts = np.clip(np.concatenate(boxes), 0.0, 1.0)
    return pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()


def _share_bounds(label: str) -> tuple[float, float] | None:
    """Returns the range a share's axis may span, from its label: 0..1 for a CDF or share, 0..100 in %."""
    words = label.lower()
    if "%" in words:
        return 0.0, 100.0
    if any(w in words for w in ("cdf", "probability", "share")):
        return 0.0, 1.0
    return None


def _range_defects(ax, name: str, renderer) -> list[str]:
    """Returns the axes of a panel that run far beyond its data, or a share's axis beyond its 0..1 (0..100 %)."""
    defects = []
    for axis_name, label, limits in (("x", ax.get_xlabel(), ax.get_xlim()), ("y", ax.get_ylabel(), ax.get_ylim())):
        bounds = _share_bounds(label)
        if bounds is not None:
            slack = 0.05 * (bounds[1] - bounds[0])
            if min(limits) < bounds[0] - slack or max(limits) > bounds[1] + slack:
                defects.append(f"{name}: the {axis_name} axis ({label}) runs to {min(limits):.3g}..{max(limits):.3g}, "
                               f"beyond {bounds[0]:g}..{bounds[1]:g}")
    if ax.get_aspect() != "auto":  # an equal aspect sets one axis's extent from the other's
        return defects
    for axis_name, at in (("x", 0), ("y", 2)):
        boxes = [_data_box(a, renderer) for a in getattr(ax, f"get_shared_{axis_name}_axes")().get_siblings(ax)]
        boxes = [b for b in boxes if b is not None]  # a shared axis: what its panels draw together
        if boxes:
            lo, hi = min(b[at] for b in boxes), max(b[at + 1] for b in boxes)
            if hi - lo > 0.05 and max(lo, 1.0 - hi) > EMPTY_SHARE * (hi - lo):
                side = ("below" if axis_name == "y" else "left of") if lo > 1.0 - hi else \
                    ("above" if axis_name == "y" else "right of")
                defects.append(f"{name}: the {axis_name} axis runs far beyond its data ({100 * max(lo, 1.0 - hi):.0f} "
                               f"% of the panel empty {side} it)")
    return defects


def _bound_defects(ax, name: str) -> list[str]:
    """Returns the upper bounds of a panel drawn as values: a bound artist (gid "... (upper bound)") on a line or
    with a mark that does not point down, or any other line through the paper's bound PAPER_BOUND itself."""
    defects = []
    for line in ax.lines:
        gid = line.get_gid() or ""
        if gid.endswith(BOUND_GID):
            if _line_look(line)[0] is not None or not _points_down(line.get_marker()):
                defects.append(f"{name}: the {gid} is drawn as a value (a line or a mark not pointing down)")
            continue
        try:
            ys = np.asarray(line.get_ydata(), float)
        except (TypeError, ValueError):
            continue
        if np.any(ys == PAPER_BOUND):
            defects.append(f"{name}: {gid or line.get_label()} draws the paper's <{PAPER_BOUND:g} as the value "
                           f"{PAPER_BOUND:g}")
    return defects


def figure_defects(fig) -> list[str]:
    """Returns what is wrong with a drawn figure: a legend outside its axes (an axes legend) or off the canvas or
    over a panel (a figure legend), a legend entry drawn nowhere in its axes (a figure legend: in no panel), text
    off the canvas, overlapping tick labels, an axis running far beyond its data or a share's axis beyond 0..1,
    an upper bound drawn as a value, and codecs whose legend entries or artists (gid = codec name) do not have one
    colour each."""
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
            defects += _legend_defects(legend, name, _data_artists(ax))
            legend_pairs(legend)
        for artist in [*ax.lines, *ax.collections, *ax.patches]:
            codec = _codec_of(artist.get_gid() or "")
            if codec and _colour_of(artist) is not None:
                pairs.append((codec, _colour_of(artist)))
        defects += _range_defects(ax, name, renderer) + _bound_defects(ax, name)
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
    everything = [a for ax, _ in panels for a in _data_artists(ax)]
    for legend in fig.legends:
        lbox = legend.get_window_extent(renderer)
        if not _inside(lbox, canvas):
            defects.append("the figure legend leaves the canvas")
        for ax, _ in panels:
            if _overlaps(lbox, ax.get_tightbbox(renderer)):
                defects.append(f"the figure legend covers the panel {ax.get_title() or 'axes'!r}")
        defects += _legend_defects(legend, "the figure legend", everything)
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
    return [(title, ref + [c for c in cs if c != "none"] if k else cs) for k, (title, cs) in enumerate(
        (("the paper's codecs", paper), ("their scale-equivariant variants (issue 14)", variants),
         ("baselines", rest))) if [c for c in cs if c != "none"]]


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
