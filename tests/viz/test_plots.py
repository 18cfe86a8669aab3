"""Loss-curve PNGs and their axes."""

from __future__ import annotations

import cv2
import numpy as np

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.viz import plots


def test_loss_curves_png(tmp_path):
    records = [{"step": s, "split": "train", "loss": 1.0 / s, "kl": 0.1} for s in range(1, 20)]
    records.append(
        {"step": 10, "split": "val", "loss": 0.2, "trans_rmse_mm": 3.0, "rot_err_deg": 1.0}
    )
    path = plots.loss_curves(records, tmp_path / "c.png", title="t")
    img = cv2.imread(str(path))
    assert img.shape == (400, 1120, 3)


def test_plot_puts_larger_values_higher_on_a_log_axis():
    x = np.arange(10.0)
    red, blue = (255, 0, 0), (0, 0, 255)
    panel = plots.Panel(
        "t",
        (
            plots.Series("one", x, np.ones(10), color=red),
            plots.Series("hundred", x, np.full(10, 100.0), color=blue),
            plots.Series("gaps", x, np.array([1, np.nan, 0, -1, 5, 5, 5, np.inf, 5, 5.0])),
        ),
    )
    img = plots.render([panel], panel_size=(300, 200))
    assert img.shape == (200, 300, 3)

    def rows_of(color):
        hit = np.all(img[:, :150] == color, axis=-1)  # left part: clear of the legend
        return np.flatnonzero(hit.any(axis=1))

    r_one, r_hundred = rows_of(red), rows_of(blue)
    assert r_one.size and r_hundred.size
    # Top margin 36 px, bottom 46: the plot spans rows 36..154; 1 and 100 are its ends, padded
    # by 5 % of the (log) range, so 100 sits near row 36 + 0.05/1.1 * 118 and 1 near 154 - that.
    assert abs(r_hundred.mean() - (36 + 118 * 0.05 / 1.1)) < 3
    assert abs(r_one.mean() - (154 - 118 * 0.05 / 1.1)) < 3


def test_nice_ticks():
    np.testing.assert_allclose(plots.nice_ticks(0, 2800), [0, 500, 1000, 1500, 2000, 2500])
    np.testing.assert_allclose(plots.nice_ticks(0.13, 0.61, 5), [0.2, 0.3, 0.4, 0.5, 0.6])
