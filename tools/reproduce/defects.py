"""What a reader would trip over in a figure, read from matplotlib's own extents (not pixels): `figure_defects(fig)`.

A legend that leaves its axes or the canvas or covers a panel, a legend entry drawn nowhere in its panel, text off
the canvas, tick labels that overlap, an axis running far beyond its data or a share beyond 0..1 (0..100 %), an
upper bound drawn as a value, a codec in two colours, two codecs in one colour. `dmpc reproduce` logs every defect
it finds; tests/test_figures.py asserts there are none.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from tools.reproduce.style import (
    BOUND_GID,
    BOUND_MARKER,
    CODEC_ORDER,
    PAPER_BOUND,
    STYLE_KEY,
    VARIANT_SUFFIX,
    _rgba,
)

EMPTY_SHARE = 0.25  # an axis whose view leaves more than this share of its data's extent empty at one end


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
