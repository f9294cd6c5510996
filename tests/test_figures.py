"""The reproduce figures a reader sees: legends inside their axes or on the canvas and naming what is drawn, labels
apart, axes that fit their data, upper bounds drawn as bounds, one colour per codec.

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
from tools.reproduce.figures import (  # noqa: E402
    BOUND_GID,
    CODEC_ORDER,
    PAPER_BOUND,
    Trace,
    cdf_figure,
    channel_figure,
    codec_style,
    figure_defects,
    value_figure,
)
from tools.reproduce.main import HORIZONS, PAPER_CHANNEL, PAPER_H20, PAPER_HORIZONS, VARIABLE_H  # noqa: E402

CODECS = [c for c in CODEC_ORDER if c in codec_names()]


def _value_rows(by_n: bool) -> list[list]:
    """Returns rows shaped like a table-h20 (by_n) or table-horizons table's, the paper's numbers in the `all` rows
    ("<1e-16" where the paper prints that)."""
    rng = np.random.default_rng(0)
    rows = []
    for k, c in enumerate(CODECS):
        for h in ([20] if by_n else HORIZONS):
            if not by_n and c not in VARIABLE_H and c != "none":
                continue
            for n in (2, 3, 4, 5, 6, "all"):
                mean = 10.0 ** (-22 + 2 * k + rng.uniform(-1, 1))
                paper = (PAPER_H20.get(c) if by_n else PAPER_HORIZONS.get((c, h))) if n == "all" else None
                rows.append([c, h, n, 20, mean, 10 * mean, mean / 10,
                             *(["<1e-16" if v is None else v for v in paper] if paper else ["", "", ""])])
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


def _cdf_cells(variants: bool = True) -> dict[tuple[str, int], list[float]]:
    rng = np.random.default_rng(1)
    by_codec = {(c, 20): list(10.0 ** rng.uniform(-12, -2, 20)) for c in CODECS}
    by_codec |= {(c, h): list(10.0 ** rng.uniform(-12, -2, 20)) for c in VARIABLE_H for h in HORIZONS if h != 20}
    return {k: v for k, v in by_codec.items() if variants or not k[0].endswith("-s")}


def test_cdf_figure_has_no_defects_with_every_codec_and_horizon():
    fig = cdf_figure(_cdf_cells())
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["H = 20, every codec"] + [f"{c}, every H" for c in VARIABLE_H]  # a panel per codec, not codec x H
    codecs, horizons = ([t.get_text() for t in legend.get_texts()] for legend in fig.legends)
    assert codecs == CODECS  # at H = 20, in CODEC_ORDER
    assert horizons[:len(HORIZONS) + 1] == [f"H = {h}" for h in sorted({*HORIZONS, 20})]
    assert all(ax.get_ylim() == (0.0, 1.02) for ax in fig.axes)
    assert figure_defects(fig) == []
    plt.close(fig)
    fig = cdf_figure(_cdf_cells(variants=False))
    assert len(fig.axes) == 1 + len(VARIABLE_H) // 2  # no variant records: no empty row of panels
    assert figure_defects(fig) == []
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
    means = {(c, h): 1.7 * 10.0 ** (-20 + k) for k, c in enumerate(CODECS) for h in (20, *HORIZONS)
             if h == 20 or c in VARIABLE_H or c == "none"}
    theirs = {k: None if k[0] == "none" and k[1] > 24 else v * 1e-3 for k, v in means.items()}  # and "<1e-16"
    return {"example": paper.example_task_figure(every),
            "mean over H": paper.mean_cost_over_h_figure(means, theirs),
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
            if artist.get_gid():  # a codec's name, or "<codec> (upper bound)"
                get = getattr(artist, "get_color", None) or artist.get_facecolor
                c = get()
                out.setdefault(artist.get_gid().removesuffix(BOUND_GID), set()).add(to_rgb(c[0] if np.ndim(c) == 2
                                                                                          else c))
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


# The kinds of defect issue 26 found by looking at the figures, each shown failing on a figure drawn the old way and
# passing on the figure drawn now.

def _bound_lines(fig) -> list:
    return [line for ax in fig.axes for line in ax.lines if (line.get_gid() or "").endswith(BOUND_GID)]


def test_an_upper_bound_drawn_as_a_value_is_caught():
    means = {("none", h): 1.3e-23 for h in (22, 23, 24)} | {("lstmp", h): 2.2e-5 for h in (22, 23, 24)}
    paper_values = {("none", 22): 5.27e-16, ("none", 23): None, ("none", 24): 1.57e-15,
                    ("lstmp", 22): 6.7e-7, ("lstmp", 23): 1.5e-7, ("lstmp", 24): 2.8e-7}
    old = paper.mean_cost_over_h_figure(means, {k: PAPER_BOUND if v is None else v for k, v in paper_values.items()})
    assert figure_defects(old) == ["axes: none draws the paper's <1e-16 as the value 1e-16"]  # as report.py drew it
    plt.close(old)
    fig = paper.mean_cost_over_h_figure(means, paper_values)
    assert figure_defects(fig) == []
    (bound,) = _bound_lines(fig)
    assert bound.get_gid() == "none (upper bound)" and list(bound.get_xydata()[:, 1]) == [PAPER_BOUND]
    bound.set_linestyle("-")  # a bound joined to the values by a line, or marked like a value
    assert figure_defects(fig) == ["axes: the none (upper bound) is drawn as a value (a line or a mark not pointing "
                                   "down)"]
    bound.set_linestyle("None")
    bound.set_marker("o")  # and the legend's bound then matches nothing drawn
    assert [d for d in figure_defects(fig) if "upper bound" in d][0].startswith("axes: the none (upper bound) is "
                                                                               "drawn as a value")
    plt.close(fig)


def test_the_tables_upper_bounds_are_drawn_as_bounds():
    fig = value_figure("table-horizons", _value_rows(False))
    bounds = _bound_lines(fig)
    assert {line.get_gid() for line in bounds} == {"none (upper bound)"}
    assert sorted(bounds[0].get_xdata()) == sorted(h for (c, h), v in PAPER_HORIZONS.items() if c == "none"
                                                   and h in HORIZONS and v[0] is None)
    assert figure_defects(fig) == []
    plt.close(fig)


def test_an_axis_running_far_beyond_its_data_is_caught():
    rows = [[c, n, h, p, 200, 5, f"{mine:.1f}", f"{theirs:.2f}", 1e-3, 349]
            for mine, ((n, h, p, c), theirs) in zip(np.linspace(10, 99, len(PAPER_CHANNEL)), PAPER_CHANNEL.items(),
                                                    strict=True)]
    fig = channel_figure(rows)
    assert figure_defects(fig) == []
    fig.axes[0].set_ylim(0, 135)  # the old room above 100 % for a legend
    found = figure_defects(fig)
    assert any("runs to 0..135, beyond 0..100" in d for d in found)
    assert any("the y axis runs far beyond its data" in d and "empty above" in d for d in found)
    plt.close(fig)
    fig = cdf_figure(_cdf_cells())
    assert figure_defects(fig) == []
    fig.axes[0].set_ylim(0, 1.45)  # a CDF is 0..1
    found = figure_defects(fig)
    assert found[0] == "H = 20, every codec: the y axis (empirical CDF) runs to 0..1.45, beyond 0..1"
    assert len(found) == 2 and "the y axis runs far beyond its data" in found[1] and "empty above it" in found[1]
    plt.close(fig)
    fig = value_figure("table-h20", _value_rows(True))
    assert figure_defects(fig) == []
    fig.axes[0].set_xlim(1.5, 12)  # not a share: far beyond the data only
    assert [d for d in figure_defects(fig) if "beyond" in d] == [
        "the paper's codecs: the x axis runs far beyond its data (46 % of the panel empty right of it)"]
    plt.close(fig)


def test_a_legend_entry_drawn_nowhere_in_its_panel_is_caught(paper_figures):
    from matplotlib.lines import Line2D

    fig = paper_figures["example"]
    paths, values, _ = fig.axes
    handles = paths.get_legend().legend_handles
    assert [t.get_text() for t in paths.get_legend().get_texts()] == ["none", "shred", "lstm-ffl", "start", "goal"]
    assert len(values.get_legend().get_texts()) == len(CODECS) + 1  # every codec's value function, and shred-s
    assert figure_defects(fig) == []
    cell_lstm = Line2D([], [], label="cell-lstm", **codec_style("cell-lstm"))  # drawn on the right only
    paths.legend(handles=[*handles, cell_lstm], labels=["none", "shred", "lstm-ffl", "start", "goal", "cell-lstm"])
    assert figure_defects(fig) == ["N = 2: paths; arrows: orientation of none: the legend entry 'cell-lstm' is drawn "
                                   "nowhere in its panel"]
    paths.legend(handles=handles, labels=["none", "shred", "lstm-ffl", "start", "goal"])
    assert figure_defects(fig) == []
    fig = paper.value_panels_figure({"p_bar = 3": [_trace("none", 8)], "p_bar = 12": [_trace("none", 8)]})
    assert figure_defects(fig) == []
    fig.legends[0].remove()
    paper._legend(fig, ["none", "lstm-fflh"])  # a codec no panel draws
    assert figure_defects(fig) == ["the figure legend: the legend entry 'lstm-fflh' is drawn nowhere in its panel"]
    plt.close(fig)


def test_each_caption_says_as_many_repetitions_as_were_run():
    from tools.reproduce.main import CHANNEL_CASES, jobs_for
    from tools.reproduce.report import FIGURE_RUNS, PAPER_FIGURES

    captions = {stem: text for blocks in PAPER_FIGURES.values() for stem, text in blocks}
    runs = {r.name: r for r in FIGURE_RUNS}
    table = jobs_for("table-channel", None, ["none"])
    for r in runs.values():
        if r.parking:  # an embedded experiment: as many repetitions as table-channel ran of its case
            assert r.repetitions == sum((j.agents, j.horizon, j.iterations) == (r.agents, r.horizon, r.iterations)
                                        for j in table)
    assert len(runs) == 1 + len(CHANNEL_CASES)
    assert f"best of {runs['n8-h20-p3'].repetitions} repetitions" in captions["value-n8-h20"]
    assert runs["n8-h20-p3"].repetitions == runs["n8-h20-p12"].repetitions
    assert f"of {runs['parking-n4-p27'].repetitions} repetitions" in captions["parking-n4-p27"]
    assert f"({runs['n8-h25-p10'].repetitions} per codec)" in captions["n8-h25-p10"]


def test_a_table_of_none_alone_draws_one_panel():
    """`dmpc reproduce table-h20 --codecs none` raised in matplotlib (a figure of 0 panels)."""
    from tools.reproduce.figures import _families

    assert _families(["none"]) == [("no codec: the reference alone", ["none"])]
    assert _families([]) == []
