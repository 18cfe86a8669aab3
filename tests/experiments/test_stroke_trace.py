"""experiments/stroke_trace.py's reading of a traced rollout (synthetic series, no rollout)."""

from __future__ import annotations

import numpy as np
import stroke_trace


def _series():
    t = 60
    stroke = np.zeros((2, t), np.int32)
    stroke[0, 20:] = 1
    stroke[0, 40:] = 2  # episode 0 finishes both strokes
    stroke[1, 20:] = 1  # episode 1 stops with stroke 2 due
    tip = np.zeros((2, t, 3))
    tip[1, -40:, :2] = [0.40, 0.02]
    tip[1, -1, :2] = [0.40, 0.021]  # drifts 1 mm over its last 40 steps
    height = np.full((2, t), 8.0)
    height[1, -40:-20] = 6.0
    return {
        "stroke_BxT": stroke,
        "down_BxT": np.zeros((2, t), bool),
        "height_mm_BxT": height,
        "to_start_mm_BxT": np.full((2, t), 19.0),
        "tip_BxTx3": tip,
        "strokes": np.int32(2),
    }


def test_a_stall_is_where_an_unfinished_clock_rests():
    series = _series()
    assert stroke_trace.stall(series, 0) is None
    s = stroke_trace.stall(series, 1)
    assert s["due_stroke"] == 2
    np.testing.assert_allclose(s["moved_mm"], 1.0, atol=1e-6)
    assert s["height_mm"] == 7.0 and s["to_start_mm"] == 19.0
    text = stroke_trace.markdown("二", "ckpt", series, 1)
    assert "| nominal 0 | 2/2 | 0 | - |" in text
    assert "| perturbed 0 | 1/2 | 0 | 2 | 1.0 | 7.0 | 19.0 |" in text
    text = stroke_trace.markdown("二", "ckpt", series, 1, first_seed=19)  # --first-seed 19
    assert "| nominal 19 | 2/2 |" in text and "| perturbed 19 | 1/2 |" in text
    assert stroke_trace.figure(series, "U+4E8C").ndim == 3
