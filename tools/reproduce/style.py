"""The look every `dmpc reproduce` figure shares: each codec's colour, line style and marker, and how an upper bound
is drawn.

`codec_style(name)` is the one place a codec gets its colour: every figure draws a codec in the same colour (and,
where a figure marks points, `codec_marker(name)`'s marker). An improved variant of a paper codec (a name with a
`-s` suffix, issue 14) shares its colour, dashed. An upper bound (the paper's "<1e-16") carries the gid
"<codec> (upper bound)" and is drawn as a bar with a downward arrow, never as a point on a line.
"""

from __future__ import annotations

from matplotlib import colormaps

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


def _bound_style(codec: str) -> dict:
    return {"ls": "None", "marker": BOUND_MARKER, "ms": 20, "mew": 1.8, "mfc": "none",
            "color": codec_style(codec)["color"], "gid": codec + BOUND_GID}


def _rgba(color) -> tuple:
    from matplotlib.colors import to_rgba

    if hasattr(color, "ndim") and getattr(color, "ndim", 0) == 2:  # a collection's array of colours
        color = color[0]
    return to_rgba(color)
