"""One episode's scores, rollout groups, the eval config, JSON-ready numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import reference_plan

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.errors import ConfigError
from calligrax.eval import episodes
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.world import scene

BOX = glyphs.WritingBox()

# --------------------------------------------------------------------------------------------
# Host-side pieces of the evaluation (no engine).


def test_score_episode_against_the_expert_itself():
    glyph = glyphs.load_glyph("一")
    plan = reference_plan()
    cfg = EvalConfig(seeds=1)
    # The reference rendering at the expert's ink width is a perfect canvas.
    width = cfg.score.reference_width_mm / 100.0 * glyphs.KANJIVG_SIZE
    perfect = glyphs.render_reference(glyph, 200, width)
    paper_z = float(scene.PAPER_CENTER[2])
    tip = plan.pose_Tx7[:, :3].copy()
    s = episodes.score_episode(tip, perfect, glyph, plan, paper_z, cfg)
    assert s["completion"] and s["finite"] and not s["departed"]
    assert s["dtw_mm"] == pytest.approx(0.0, abs=1e-9)
    assert s["first_departure_step"] == -1
    assert s["pen_down_steps"] == plan.pen_down_T.sum()

    # 6 mm sideways from step 100 on: departs exactly there (tolerance 5 mm).
    t0 = int(np.argmax(plan.pen_down_T))
    moved = tip.copy()
    moved[100:, 1] += 0.006
    assert t0 < 100
    s = episodes.score_episode(moved, perfect, glyph, plan, paper_z, cfg)
    assert s["first_departure_step"] == 100 and s["departed"] and s["dtw_mm"] > 0

    # Starting 3 cm away (a perturbed initial pose) is not a departure: the approach is left out.
    start = tip.copy()
    start[:t0, 0] += 0.03
    assert (
        episodes.score_episode(start, perfect, glyph, plan, paper_z, cfg)["first_departure_step"]
        == -1
    )

    # A diverged path: scored up to the first non-finite step, departed there.
    broken = tip.copy()
    broken[120:] = np.nan
    s = episodes.score_episode(broken, perfect, glyph, plan, paper_z, cfg)
    assert not s["finite"] and s["first_departure_step"] == 120

    # Never touching the paper: no DTW (NaN, written as null).
    lifted = tip + [0, 0, 0.01]
    blank = np.full((200, 200), 255, np.uint8)
    s = episodes.score_episode(lifted, blank, glyph, plan, paper_z, cfg)
    assert np.isnan(s["dtw_mm"]) and not s["completion"] and s["pen_down_steps"] == 0


def test_groups_pad_to_one_shape():
    assert [g.tolist() for g in episodes.rollout_groups(5, None)] == [[0, 1, 2, 3, 4]]
    assert [g.tolist() for g in episodes.rollout_groups(5, 2)] == [[0, 1], [2, 3], [4, 4]]
    assert [g.tolist() for g in episodes.rollout_groups(4, 9)] == [[0, 1, 2, 3]]


def test_eval_config_is_validated():
    for bad in (
        dict(seeds=0),
        dict(first_seed=-1),
        dict(batch=0),
        dict(lighting_scale=-1.0),
        dict(max_steps=1),
        dict(video_size=33),
    ):
        with pytest.raises(ConfigError):
            EvalConfig(**bad)


def test_nan_becomes_null():
    out = episodes.nan_to_none({"a": float("nan"), "b": (1, np.float32(2.5)), "c": np.bool_(True)})
    assert json.dumps(out) == '{"a": null, "b": [1, 2.5], "c": true}'
