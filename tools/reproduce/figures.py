"""The reproduce figures' look: one colour per codec in every figure, legends inside their axes, labels apart.

    python -c "from tools.reproduce.figures import codec_style; print(codec_style('shred'))"

`codec_style(name)` is the one place a codec gets its colour: every figure of `dmpc reproduce` draws a
codec in the same colour. An improved variant of a paper codec (a name with a `-s` suffix, issue 14)
shares its colour, dashed. `figure_defects(fig)` reads matplotlib's own extents (not pixels) and returns
what a reader would trip over: a legend that leaves its axes, tick labels that overlap, two codecs in
one colour. `dmpc reproduce` logs every defect it finds; tests/test_figures.py asserts there are none.
"""

from __future__ import annotations

from matplotlib import colormaps

# The codecs of dmpc.codec.codec_names(), in a fixed order: tab20's dark shades first, so neighbours differ.
CODEC_ORDER = ("none", "shred", "cell-lstm", "lstmp", "lstm-ffl", "lstm-fflh", "ae", "dct10", "pca10", "f16", "f32")
_PALETTE = [colormaps["tab20"](i) for i in range(0, 20, 2)] + [colormaps["tab20"](i) for i in range(1, 20, 2)]
VARIANT_SUFFIX = "-s"  # an improved variant draws dashed in its paper codec's colour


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


def figure_defects(fig) -> list[str]:
    """Returns what is wrong with a drawn figure: legends outside their axes, overlapping tick labels, codecs
    sharing a colour (legend entries named like codecs)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    defects = []
    colors: dict[tuple, str] = {}
    for ax in fig.axes:
        box = ax.get_window_extent(renderer)
        legend = ax.get_legend()
        if legend is not None:
            lbox = legend.get_window_extent(renderer)
            if lbox.x0 < box.x0 - 1 or lbox.x1 > box.x1 + 1 or lbox.y0 < box.y0 - 1 or lbox.y1 > box.y1 + 1:
                defects.append(f"{ax.get_title() or 'axes'}: the legend leaves its axes")
            for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
                label = text.get_text()
                base = label.removesuffix(VARIANT_SUFFIX)
                if base not in CODEC_ORDER or handle is None:
                    continue
                get = getattr(handle, "get_color", None) or handle.get_facecolor
                rgba = tuple(round(float(c), 3) for c in _rgba(get()))
                if colors.setdefault(rgba, base) != base:
                    defects.append(f"{colors[rgba]} and {base} share a colour")
        for axis_name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            labels = [t for t in axis.get_ticklabels() if t.get_visible() and t.get_text()]
            boxes = [t.get_window_extent(renderer) for t in labels]
            for i in range(len(boxes) - 1):
                if _overlaps(boxes[i], boxes[i + 1]):
                    defects.append(f"{ax.get_title() or 'axes'}: {axis_name} tick labels {labels[i].get_text()!r} and "
                                   f"{labels[i + 1].get_text()!r} overlap")
    return defects


def _rgba(color) -> tuple:
    from matplotlib.colors import to_rgba

    if hasattr(color, "ndim") and getattr(color, "ndim", 0) == 2:  # a collection's array of colours
        color = color[0]
    return to_rgba(color)
