"""The sweep plots (figures 5.5-5.10) read as figures: labelled axes, legends beside the data
rather than over it, and no infinite bands where too few episodes give no interval."""

import math

import matplotlib
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.collections import PolyCollection

from analysis.table import TITLES, Row, draw_panel, panel_figure, sweep_figure, write_plots

INF = math.inf


def _row(name, lam, value, interval, episodes=3, row=1):
    stats = dict.fromkeys(TITLES, value)
    return Row(
        row=row, name=name, source=f"agent:{name}", lam=lam, action_kl=0.0,
        episode_score_std=0.0, raw_reward_score=0.0, raw_score_mean=0.0, raw_score_std=0.0,
        length_mean=0.0, length_std=0.0, episodes=episodes,
        intervals={k: interval(k) for k in TITLES}, **stats,
    )  # fmt: skip


def _rows():
    """Two human episodes, as in the shipped sample: the Z-scores' resamples can have no spread,
    so their intervals run to infinity; the other statistics have finite ones."""

    def finite_or_not(value):
        return lambda k: (value - 1, INF) if k in ("reward_score", "length_score") else (0, 2)

    rows = [_row("human", None, 1.0, finite_or_not(1.0), episodes=2, row=None)]
    rows += [_row("a2c", None, 5.0, finite_or_not(5.0))]
    rows += [
        _row(f"hybrid_lam_{lam}", lam, 1.0 + lam, finite_or_not(1.0 + lam)) for lam in (0, 1, 2)
    ]
    return rows


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_an_interval_that_cannot_be_estimated_is_not_drawn_and_the_panel_says_so():
    fig, ax = plt.subplots()
    note = draw_panel(ax, _rows(), "reward_score")
    assert note == "no 95% interval: 2 human episodes are too few (a resample can have no spread)"
    assert note in [t.get_text() for t in ax.texts]
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert bands == []  # no band for the hybrid, none for the reference rows
    assert not ax.patches  # axhspan draws patches
    low, high = ax.get_ylim()
    assert low > -1 and high < 10  # the view is the data's, not an infinite band's
    assert ax.get_ylabel()
    # a statistic with finite intervals gets its bands and no note
    fig2, ax2 = plt.subplots()
    assert draw_panel(ax2, _rows(), "action_pair_kl") is None
    assert len([c for c in ax2.collections if isinstance(c, PolyCollection)]) == 1
    assert len(ax2.patches) == 2
    plt.close(fig)
    plt.close(fig2)


def test_a_partly_missing_interval_names_its_rows():
    rows = _rows()
    rows[1].intervals["action_pair_kl"] = (4.0, INF)  # a2c only
    fig, ax = plt.subplots()
    note = draw_panel(ax, rows, "action_pair_kl")
    assert note.startswith("no 95% interval for a2c: 2 human episodes are too few")
    assert len(ax.patches) == 1  # the human row's band is still drawn
    plt.close(fig)


@pytest.mark.parametrize("figure", ["sweep", "panel"])
def test_every_axis_is_labelled_and_no_legend_covers_data(figure):
    rows = _rows()
    fig = (
        sweep_figure(rows, list(TITLES))
        if figure == "sweep"
        else panel_figure(rows, "episode_score")
    )
    fig.canvas.draw()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert axes and all(ax.get_ylabel() and ax.get_xlabel() == "lambda" for ax in axes)
    legends = [*fig.legends, *(ax.get_legend() for ax in axes if ax.get_legend())]
    assert len(legends) == 1
    labels = [t.get_text() for t in legends[0].get_texts()]
    assert labels == ["hybrid", "human", "a2c"]  # every row once, in its colour order
    box = legends[0].get_window_extent()
    for ax in axes:
        assert not _overlaps(box, ax.get_window_extent())
    if figure == "sweep":
        assert fig._suptitle.get_fontsize() >= 11  # a caption that can be read
    plt.close(fig)


def test_write_plots_writes_one_figure_per_statistic_and_the_sweep(tmp_path):
    written = write_plots(_rows(), tmp_path)
    assert sorted(p.name for p in written) == sorted([*(f"{k}.png" for k in TITLES), "sweep.png"])
    assert all(p.stat().st_size > 10_000 for p in written)


def test_write_plots_never_writes_over_what_is_not_a_regular_file(tmp_path):
    from collector.errors import InvadersError

    first = tmp_path / f"{next(iter(TITLES))}.png"
    first.mkdir()  # a folder where the first figure belongs: kept, and one sentence
    (first / "keep").write_text("mine")
    with pytest.raises(InvadersError, match=rf"{first.name} exists and is not a regular file"):
        write_plots(_rows(), tmp_path)
    assert (first / "keep").read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no temporary file left
    link = tmp_path / "elsewhere.png"
    (tmp_path / "sweep").mkdir()
    (tmp_path / "sweep" / f"{first.name}").symlink_to(link)  # nor through a link
    with pytest.raises(InvadersError, match="is not a regular file"):
        write_plots(_rows(), tmp_path / "sweep")
    assert not link.exists()
