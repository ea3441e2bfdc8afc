"""Training curves: viz.render_line_charts, train_utils.metric_series / training_curve_panels /
write_training_curves, experiments.plot_metrics, and the trainers' curves.png."""

import json

import numpy as np
import pytest
from PIL import Image

from chronodreamer_jax import train_utils, viz

BLUE = np.array(viz.CHART_COLOURS[0])


def _pixels_of(image, colour):
    """(rows, cols) of the pixels within 8 of ``colour`` on every channel."""
    return np.nonzero((np.abs(image.astype(int) - np.asarray(colour)) <= 8).all(axis=-1))


def _plot_area(image, title=False, panel_width=440, panel_height=240):
    """(top, bottom, left, right) pixel bounds of the first panel's plot area."""
    left, right, head, foot = viz.CHART_MARGINS
    top = 30 if title else 6
    return top + head, top + panel_height - foot, left, panel_width - right


def test_a_rising_line_goes_from_the_bottom_left_to_the_top_right_of_its_panel():
    x = np.arange(11.0)
    image = viz.render_line_charts({"rising": {"y": (x, x / 10)}}, columns=1)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    top, bottom, left, right = _plot_area(image)
    rows, cols = _pixels_of(image, BLUE)
    inside = (cols > left + 1) & (cols < right - 1) & (rows > top) & (rows < bottom)
    rows, cols = rows[inside], cols[inside]
    # The legend sits in the corner the line leaves free (bottom right: a rising line fills the top
    # right and the bottom left); away from it, the line spans the area's width and climbs from
    # its bottom-left corner to its top-right one (rows grow downwards), as the y range is padded 5%.
    line = ~((cols > right - 60) & (rows > bottom - 30))
    rows, cols = rows[line], cols[line]
    assert cols.min() <= left + 3 and cols.max() >= right - 3
    first, last = rows[cols <= cols.min() + 1].mean(), rows[cols >= cols.max() - 1].mean()
    height = bottom - top
    assert abs(first - (bottom - height / 1.1 * 0.05)) <= 3 and abs(last - (top + height / 1.1 * 0.05)) <= 3
    # Straight: every column's pixels lie within 3 rows of the line from first to last.
    expected = first + (cols - cols.min()) / (cols.max() - cols.min()) * (last - first)
    assert np.abs(rows - expected).max() <= 3


def test_a_constant_series_is_one_flat_line_and_a_nan_breaks_it():
    x = np.arange(20.0)
    y = np.full(20, 3.0)
    flat = viz.render_line_charts({"flat": {"c": (x, y)}}, columns=1)
    top, bottom, left, right = _plot_area(flat)
    rows, cols = _pixels_of(flat, BLUE)
    line = (rows > top) & (rows < bottom) & (cols > left + 1) & (cols < right - 1)
    level = np.median(rows[line])
    assert abs(level - (top + bottom) / 2) <= 2  # a flat series sits in the middle of its padded range
    on_level = line & (np.abs(rows - level) <= 2)
    assert cols[on_level].min() <= left + 3 and cols[on_level].max() >= right - 3
    assert (line & ~on_level & (rows > top + 40)).sum() == 0  # nothing else below the legend's corner
    y[8:12] = np.nan
    gap = viz.render_line_charts({"flat": {"c": (x, y)}}, columns=1)
    rows, cols = _pixels_of(gap, BLUE)
    on_line = cols[np.abs(rows - level) <= 2]
    x_px = lambda v: left + (v - 0) / 19 * (right - left)  # noqa: E731 - x maps 0..19 onto the area
    assert not ((on_line > x_px(7) + 3) & (on_line < x_px(12) - 3)).any()  # nothing drawn over the NaNs
    assert (on_line < x_px(7)).any() and (on_line > x_px(12)).any()


def test_panels_are_laid_out_in_columns_and_series_take_the_palette_in_order():
    x = np.arange(5.0)
    panels = {f"p{i}": {"a": (x, x), "b": (x, -x)} for i in range(3)}
    two = viz.render_line_charts(panels, columns=2, panel_width=300, panel_height=200, title="t")
    assert two.shape == (30 + 2 * 200, 2 * 300, 3)
    one = viz.render_line_charts(panels, columns=1, panel_width=300, panel_height=200)
    assert one.shape == (6 + 3 * 200, 300, 3)
    for colour in viz.CHART_COLOURS[:2]:
        assert _pixels_of(two, colour)[0].size > 50
    assert _pixels_of(two, viz.CHART_COLOURS[2])[0].size == 0


def test_render_line_charts_rejects_bad_input():
    x = np.arange(3.0)
    with pytest.raises(ValueError, match="at least one panel"):
        viz.render_line_charts({})
    with pytest.raises(ValueError, match="panel 'p' has no series"):
        viz.render_line_charts({"p": {}})
    with pytest.raises(ValueError, match=r"series 's' of panel 'p': x \(3,\) and y \(2,\)"):
        viz.render_line_charts({"p": {"s": (x, x[:2])}})
    with pytest.raises(ValueError, match="x has non-finite"):
        viz.render_line_charts({"p": {"s": (np.array([0.0, np.nan, 2.0]), x)}})
    with pytest.raises(ValueError, match="columns"):
        viz.render_line_charts({"p": {"s": (x, x)}}, columns=0)
    # All values NaN: drawn, with a note instead of a line, and the legend naming the series.
    image = viz.render_line_charts({"p": {"s": (x, np.full(3, np.nan))}})
    assert _pixels_of(image, BLUE)[0].size == 11 * 9  # the legend's 10 x 8 swatch, its edges included


def test_nice_ticks_are_round_and_inside_the_range():
    np.testing.assert_allclose(viz._nice_ticks(20, 300), [50, 100, 150, 200, 250, 300])  # 6 of step 50, not 3 of 100
    np.testing.assert_allclose(viz._nice_ticks(-0.03, 0.97), [0.0, 0.2, 0.4, 0.6, 0.8])
    ticks = viz._nice_ticks(5.43, 5.47)
    assert ticks.min() >= 5.43 and ticks.max() <= 5.47 and 3 <= len(ticks) <= 6


def _records():
    # Steps 10-30, then a resume from step 20 that logs 30 again with another value, and a NaN loss.
    return [{"step": 10, "time": 0.0, "loss": 3.0, "loss_video": 2.0, "acc_video": 0.1, "tokens_per_s": 100.0,
             "step_s": 1.0},
            {"step": 20, "time": 1.0, "loss": 2.0, "loss_video": 1.5, "acc_video": 0.2, "tokens_per_s": 110.0,
             "step_s": 1.0},
            {"step": 30, "time": 2.0, "loss": 9.0, "loss_video": 1.2, "acc_video": 0.3, "tokens_per_s": 90.0,
             "step_s": 1.0},
            {"step": 30, "time": 3.0, "loss": 1.5, "loss_video": 1.1, "acc_video": 0.35, "tokens_per_s": 95.0,
             "step_s": 1.0},
            {"step": 40, "time": 4.0, "loss": None, "loss_video": 1.0, "acc_video": 0.4, "tokens_per_s": 99.0,
             "step_s": 1.0}]


def test_metric_series_sorts_by_step_and_keeps_a_resumed_runs_record():
    steps, values = train_utils.metric_series(list(reversed(_records()[:4])) + _records()[4:], "loss")
    np.testing.assert_array_equal(steps, [10, 20, 30, 40])
    # Reversed, the first record of step 30 read is the resumed one's (1.5) and the last the killed run's (9.0).
    np.testing.assert_array_equal(values[:3], [3.0, 2.0, 9.0])
    steps, values = train_utils.metric_series(_records(), "loss")
    np.testing.assert_array_equal(values[:3], [3.0, 2.0, 1.5])
    assert np.isnan(values[3])
    assert train_utils.metric_series(_records(), "psnr")[0].size == 0


def test_training_curve_panels_group_the_metrics():
    panels = train_utils.training_curve_panels(_records())
    assert list(panels) == ["loss", "loss terms", "masked-token accuracy", "tokens / s"]
    assert list(panels["loss terms"]) == ["loss_video"] and "step_s" not in str(panels)
    chosen = train_utils.training_curve_panels(_records(), ["step_s", "loss"])
    assert list(chosen) == ["step_s", "loss"] and list(chosen["loss"]) == ["loss"]
    with pytest.raises(ValueError, match=r"metrics \['psnr'\] are not in the records"):
        train_utils.training_curve_panels(_records(), ["psnr"])
    with pytest.raises(ValueError, match="no metrics records"):
        train_utils.training_curve_panels([])
    with pytest.raises(ValueError, match="has a default panel"):
        train_utils.training_curve_panels([{"step": 1, "time": 0.0, "step_s": 1.0}])


def test_write_training_curves_and_the_cli(tmp_path):
    from experiments import plot_metrics

    with pytest.raises(FileNotFoundError, match="no metrics file"):
        train_utils.write_training_curves(str(tmp_path))
    assert train_utils.write_training_curves_or_warn(str(tmp_path)) is None
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _records()))
    path = train_utils.write_training_curves(str(tmp_path))
    assert path == str(tmp_path / "curves.png")
    width, height = Image.open(path).size
    assert (width, height) == (2 * 440, 30 + 2 * 240)  # four panels, two a row
    out = plot_metrics.main([str(tmp_path), "--keys", "loss,acc_video", "--out", str(tmp_path / "two.png")])
    assert Image.open(out).size == (2 * 440, 30 + 240)
    with pytest.raises(ValueError, match="not in the records"):
        plot_metrics.main([str(tmp_path), "--keys", "nope"])
