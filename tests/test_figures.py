"""The reproduce figures a reader sees: legends inside their axes, labels apart, one colour per codec.

    .venv/bin/python -m pytest tests/test_figures.py -q

Checked with matplotlib's own extents (tools.reproduce.figures.figure_defects), on figures drawn from records
shaped like the paper-scale runs: every codec, N = 2..6, H = 18..30, the channel table's configurations.
"""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from dmpc.codec import codec_names  # noqa: E402
from tools.reproduce.figures import CODEC_ORDER, codec_style, figure_defects  # noqa: E402
from tools.reproduce.main import HORIZONS, PAPER_CHANNEL, VARIABLE_H, cdf_figure, channel_figure, value_figure  # noqa: E402

CODECS = [c for c in CODEC_ORDER if c in codec_names()]


def _value_rows(by_n: bool) -> list[list]:
    rng = np.random.default_rng(0)
    rows = []
    for k, c in enumerate(CODECS):
        for h in ([20] if by_n else HORIZONS):
            if not by_n and c not in VARIABLE_H and h != 20:
                continue
            for n in (2, 3, 4, 5, 6, "all"):
                mean = 10.0 ** (-22 + 2 * k + rng.uniform(-1, 1))
                rows.append([c, h, n, 20, mean, 10 * mean, mean / 10])
    return rows


def test_every_codec_has_its_own_colour_and_a_variant_shares_it_dashed():
    colours = [codec_style(c)["color"] for c in CODECS]
    assert len(set(colours)) == len(CODECS)
    assert codec_style("shred-s")["color"] == codec_style("shred")["color"]
    assert codec_style("shred-s")["linestyle"] == "--" and codec_style("shred")["linestyle"] == "-"


@pytest.mark.parametrize("name", ["table-h20", "table-horizons"])
def test_value_figures_have_no_defects(name):
    fig = value_figure(name, _value_rows(name == "table-h20"))
    assert figure_defects(fig) == []
    plt.close(fig)


def test_cdf_figure_has_no_defects_with_every_codec_and_horizon():
    rng = np.random.default_rng(1)
    by_codec = {(c, 20): list(10.0 ** rng.uniform(-12, -2, 20)) for c in CODECS}
    by_codec |= {(c, h): list(10.0 ** rng.uniform(-12, -2, 20)) for c in VARIABLE_H for h in HORIZONS if h != 20}
    fig = cdf_figure(by_codec)
    assert len(fig.axes[1].get_legend().get_texts()) <= len(VARIABLE_H) + len(HORIZONS)  # codecs + H, not codecs x H
    assert figure_defects(fig) == []
    plt.close(fig)


def test_channel_figure_has_no_defects():
    rows = [[c, n, h, p, 200, 5, f"{rng:.1f}", f"{paper:.2f}", 1e-3, 349]
            for rng, ((n, h, p, c), paper) in zip(np.linspace(0, 100, len(PAPER_CHANNEL)), PAPER_CHANNEL.items(),
                                                  strict=True)]
    fig = channel_figure(rows)
    assert figure_defects(fig) == []
    plt.close(fig)


def test_the_checker_finds_each_defect():
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([1, 2], [1, 2], color="C0", label="shred")
    ax.plot([1, 2], [2, 1], color="C0", label="lstmp")  # two codecs, one colour
    ax.legend(loc="upper left", bbox_to_anchor=(1.05, 1.0))  # outside the axes
    ax.set_xticks(range(6), [f"a long tick label {i}" for i in range(6)])  # crowded
    found = " | ".join(figure_defects(fig))
    assert "legend leaves its axes" in found and "share a colour" in found and "overlap" in found
    plt.close(fig)
