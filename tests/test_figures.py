"""The reproduce figures a reader sees: legends inside their axes or on the canvas, labels apart, one colour per codec.

    .venv/bin/python -m pytest tests/test_figures.py -q

Checked with matplotlib's own extents (tools.reproduce.figures.figure_defects), on figures drawn from records
shaped like the paper-scale runs (every codec, N = 2..6, H = 18..30, the channel table's configurations) and
from synthetic closed-loop traces for the paper's figures of single runs; none runs a closed loop.
"""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from dmpc.codec import codec_names  # noqa: E402
from tools.reproduce import figures as paper  # noqa: E402
from tools.reproduce.figures import CODEC_ORDER, Trace, codec_style, figure_defects  # noqa: E402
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
    paper, variants = ([t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes[1:])
    assert len(paper) == len(variants) == len(VARIABLE_H) // 2 + len(HORIZONS)  # codecs + H, not codecs x H
    assert "lstm-fflh" in paper and "lstm-fflh-s" in variants and not set(paper) & {"lstm-fflh-s", "cell-lstm-s"}
    assert figure_defects(fig) == []
    plt.close(fig)
    fig = cdf_figure({k: v for k, v in by_codec.items() if not k[0].endswith("-s")})
    assert len(fig.axes) == 2  # no variant records: no empty third panel
    plt.close(fig)


def test_channel_figure_has_no_defects():
    rows = [[c, n, h, p, 200, 5, f"{rng:.1f}", f"{paper:.2f}", 1e-3, 349]
            for rng, ((n, h, p, c), paper) in zip(np.linspace(0, 100, len(PAPER_CHANNEL)), PAPER_CHANNEL.items(),
                                                  strict=True)]
    fig = channel_figure(rows)
    assert figure_defects(fig) == []
    plt.close(fig)


def _trace(codec: str, agents: int = 2, steps: int = 120, repetition: int = 0, seed: int = 0) -> Trace:
    rng = np.random.default_rng([seed, agents, repetition, sum(map(ord, codec))])
    heading = np.cumsum(rng.normal(0, 0.1, (steps, agents)), 0)
    xy = np.cumsum(0.2 * np.stack([np.cos(heading), np.sin(heading)], -1), 0) + np.arange(agents)[None, :, None]
    poses = np.concatenate([xy, heading[..., None]], -1)
    floor = 10.0 ** rng.uniform(-24, -4)
    values = np.maximum(1e3 * np.exp(-np.arange(steps) / 8.0), floor)
    return Trace(codec, poses, values, poses[-1], float(rng.uniform(0.1, 1.0)), repetition)


def _paper_figures() -> dict[str, object]:
    """Returns every figure of tools.reproduce.figures drawn from synthetic runs, with every codec where it takes any."""
    every = [_trace(c) for c in CODECS] + [_trace("shred-s")]
    parking = [_trace(c, 4, repetition=r) for c in ("none", "shred", "lstm-fflh") for r in range(3)]
    n8 = [_trace(c, 8, repetition=r) for c in ("none", "shred", "lstm-fflh") for r in range(3)]
    h25 = [_trace(c, 8, repetition=r) for c in ("none", "lstm-fflh") for r in range(3)]
    means = {(c, h): 10.0 ** (-20 + k) for k, c in enumerate(CODECS) for h in (20, *HORIZONS)
             if h == 20 or c in VARIABLE_H or c == "none"}
    return {"example": paper.example_task_figure(every),
            "mean over H": paper.mean_cost_over_h_figure(means, {k: v * 1e-3 for k, v in means.items()}),
            "parking": paper.parking_figure(parking, ", H = 20, p_bar = 27"),
            "N = 8": paper.value_panels_figure({"N = 8, H = 20, p_bar = 3, T_end = 800 s": n8[::3],
                                                "N = 8, H = 20, p_bar = 12, T_end = 200 s": n8}),
            "H = 25": paper.one_robot_figure(h25, 0, ", H = 25, p_bar = 10")}


@pytest.fixture(scope="module")
def paper_figures():
    figures = _paper_figures()
    yield figures
    for fig in figures.values():
        plt.close(fig)


@pytest.mark.parametrize("name", ["example", "mean over H", "parking", "N = 8", "H = 25"])
def test_the_papers_figures_of_single_runs_have_no_defects(paper_figures, name):
    assert figure_defects(paper_figures[name]) == []


def _codec_colours(fig) -> dict[str, set]:
    """Returns {codec: the colours of every artist drawn for it (gid) and of its legend entries}."""
    from matplotlib.colors import to_rgb

    out: dict[str, set] = {}
    for ax in fig.axes:
        for artist in [*ax.lines, *ax.patches, *ax.collections]:
            if artist.get_gid():
                get = getattr(artist, "get_color", None) or artist.get_facecolor
                c = get()
                out.setdefault(artist.get_gid(), set()).add(to_rgb(c[0] if np.ndim(c) == 2 else c))
    for legend in fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend()]:
        for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
            codec = text.get_text().split(" (")[0]
            if codec in CODECS or codec.removesuffix("-s") in CODECS:
                out.setdefault(codec, set()).add(to_rgb(handle.get_color()))
    return out


def test_every_figure_draws_each_codec_in_its_one_colour(paper_figures):
    from matplotlib.colors import to_rgb

    seen: dict[str, set] = {}
    for fig in paper_figures.values():
        for codec, colours in _codec_colours(fig).items():
            seen.setdefault(codec, set()).update(colours)
    assert set(CODECS) <= set(seen)
    assert {c: cs for c, cs in seen.items() if cs != {to_rgb(codec_style(c)["color"])}} == {}
    assert len({next(iter(seen[c])) for c in CODECS}) == len(CODECS)  # and no two codecs share one


def test_a_legend_moved_off_a_real_figure_is_caught(paper_figures):
    fig = paper.parking_figure([_trace(c, 4) for c in ("none", "shred", "lstm-fflh")])
    assert figure_defects(fig) == []
    fig.legends[0].set_bbox_to_anchor((1.4, 0.5), transform=fig.transFigure)  # half off the canvas, to the right
    assert "the figure legend leaves the canvas" in figure_defects(fig)
    fig.legends[0].set_bbox_to_anchor((0.5, 0.5), transform=fig.transFigure)  # over the panels
    assert any("the figure legend covers the panel" in d for d in figure_defects(fig))
    plt.close(fig)


def test_horizon_means_pool_the_runs_of_n_2_to_4():
    cells = [("lstmp", 21, 2, 6, 1.0), ("lstmp", 21, 3, 2, 5.0), ("lstmp", 21, 6, 20, 100.0), ("none", 20, 4, 1, 0.0)]
    assert paper.horizon_means(cells) == {("lstmp", 21): 2.0, ("none", 20): 0.0}


def test_the_papers_figures_go_beside_their_tables_once(tmp_path):
    from tools.reproduce.report import PAPER_FIGURES, insert_paper_figures, markdown_rows

    docs = tmp_path / "RESULTS.md"
    (tmp_path / "figures" / "paper").mkdir(parents=True)
    for blocks in PAPER_FIGURES.values():
        for stem, _ in blocks:
            (tmp_path / "figures" / "paper" / f"{stem}.png").write_bytes(b"")
    text = ("# Results\n\n## A table\n\n![table-h20](figures/results/table-h20.png)\n\n| codec | N | mean |\n|---|---|---|\n"
            "| shred | 2 | 1.50e-07 |\n| shred | all | 2.00e-07 |\n\n## Channel\n\n![table-channel](figures/results/"
            "table-channel.png)\n\n| codec |\n|---|\n| none |\n")
    docs.write_text(text)
    insert_paper_figures(docs)
    once = docs.read_text()
    insert_paper_figures(docs)
    assert docs.read_text() == once  # a rerun replaces its blocks
    assert once.count("![example-n2-h20](figures/paper/example-n2-h20.png)") == 1
    assert once.index("![table-h20]") < once.index("![example-n2-h20]") < once.index("| shred | 2 |")
    assert once.index("![table-channel]") < once.index("![parking-n4-p27]") < once.index("![n8-h25-p10]")
    assert markdown_rows(once, "A table") == [["shred", 2, 1.5e-07], ["shred", "all", 2e-07]]


def test_the_checker_finds_each_defect():
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([1, 2], [1, 2], color="C0", label="shred")
    ax.plot([1, 2], [2, 1], color="C0", label="lstmp")  # two codecs, one colour
    ax.legend(loc="upper left", bbox_to_anchor=(1.05, 1.0))  # outside the axes
    ax.set_xticks(range(6), [f"a long tick label {i}" for i in range(6)])  # crowded
    ax.set_title("a title far too long for a figure three inches wide, running off its canvas")
    found = " | ".join(figure_defects(fig))
    assert "legend leaves its axes" in found and "share a colour" in found and "overlap" in found
    assert "leaves the canvas" in found
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(3, 2), layout="constrained")
    ax.plot([1, 2], [1, 2], color="C0", gid="shred")
    ax.plot([1, 2], [2, 1], color="C1", gid="shred")  # one codec, two colours
    assert figure_defects(fig) == ["shred is drawn in two colours"]
    plt.close(fig)
