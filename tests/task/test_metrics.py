"""Tests of calligrax.task.metrics against hand-built canvases, paths and independent references."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

import calligrax  # noqa: F401  (sets the CPU XLA flags before anything imports jax)
from calligrax.errors import ConfigError
from calligrax.task import glyphs, metrics

N = 200  # pixels of the default 0.1 m writing box: 0.5 mm each
BOX = 0.1
MM_PER_PX = 1000.0 * BOX / N
WIDTH_UNITS = 4.5 / 100.0 * glyphs.KANJIVG_SIZE  # the 4.5 mm reference width


def _reference(glyph: glyphs.Glyph) -> np.ndarray:
    return glyphs.render_reference(glyph, N, WIDTH_UNITS)


def _shift(image: np.ndarray, down_mm: float, right_mm: float) -> np.ndarray:
    """The image moved `down_mm` towards its bottom and `right_mm` right, white fill."""
    matrix = np.float32([[1, 0, right_mm / MM_PER_PX], [0, 1, down_mm / MM_PER_PX]])
    return cv2.warpAffine(image, matrix, (N, N), flags=cv2.INTER_LINEAR, borderValue=255)


def _without(glyph: glyphs.Glyph, index: int) -> glyphs.Glyph:
    strokes = tuple(s for s in glyph.strokes if s.index != index)
    return glyphs.Glyph(char=glyph.char, codepoint=glyph.codepoint, strokes=strokes)


def _dense_centreline_mm(glyph: glyphs.Glyph, step_units: float = 0.25) -> np.ndarray:
    """(M, 2) centreline points in mm (x right, y down), resampled finely with np.interp."""
    points = []
    for stroke in glyph.strokes:
        p = stroke.points_Nx2
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        s = np.arange(0.0, arc[-1] + step_units, step_units).clip(max=arc[-1])
        points.append(np.stack([np.interp(s, arc, p[:, 0]), np.interp(s, arc, p[:, 1])], 1))
    return np.concatenate(points) * (1000.0 * BOX / glyphs.KANJIVG_SIZE)


def _nearest_mm(a_Mx2: np.ndarray, b_Kx2: np.ndarray) -> np.ndarray:
    """For each point of a, the distance to the nearest point of b (brute force, chunked)."""
    out = np.empty(len(a_Mx2))
    for start in range(0, len(a_Mx2), 512):
        chunk = a_Mx2[start : start + 512]
        out[start : start + 512] = np.sqrt(((chunk[:, None] - b_Kx2[None]) ** 2).sum(-1)).min(1)
    return out


# --------------------------------------------------------------------------- canvas


def test_reference_rendering_scores_complete():
    glyph = glyphs.load_glyph("永")
    score = metrics.score_canvas(_reference(glyph), glyph, BOX)
    assert score["completion"] is True
    assert score["strokes_covered"] == score["num_strokes"] == glyph.num_strokes == 5
    assert score["stroke_coverage"] == [1.0] * 5
    assert score["chamfer_mm"] < 0.5  # measured 0.16: the skeleton's pixel quantisation
    assert score["iou"] > 0.99
    assert score["stray_fraction"] == 0.0
    expected_ink = (_reference(glyph) < 128).mean()
    assert score["ink_fraction"] == pytest.approx(expected_ink)


def test_blank_canvas_scores_zero():
    glyph = glyphs.load_glyph("永")
    score = metrics.score_canvas(np.full((N, N), 255, np.uint8), glyph, BOX)
    assert score["completion"] is False
    assert score["strokes_covered"] == 0
    assert score["stroke_coverage"] == [0.0] * 5
    assert score["iou"] == 0.0
    assert score["ink_fraction"] == 0.0
    assert score["stray_fraction"] == 0.0
    assert score["chamfer_mm"] == pytest.approx(math.sqrt(2) * 100.0)  # the box diagonal


def test_hand_built_single_pixel():
    # 109 px for a 0.109 m box: 1 KanjiVG unit = 1 px = 1 mm. One horizontal stroke through
    # the centres of row 50 (v = 50.5) from u = 10 to 99, and one ink pixel at row 60,
    # column 54 (centre (54.5, 60.5)): 10 mm below the stroke.
    line = np.stack([np.linspace(10.0, 99.0, 179), np.full(179, 50.5)], 1)
    stroke = glyphs.Stroke(points_Nx2=line, kvg_type="㇐", length=89.0, index=0)
    glyph = glyphs.Glyph(char="一", codepoint=ord("一"), strokes=(stroke,))
    image = np.full((109, 109), 255, np.uint8)
    image[60, 54] = 0
    score = metrics.score_canvas(image, glyph, 0.109)
    u = np.linspace(10.0, 99.0, 100_001)
    line_to_ink = np.hypot(u - 54.5, 10.0).mean()  # mean over the line of the distance
    assert score["chamfer_mm"] == pytest.approx(0.5 * (line_to_ink + 10.0), abs=0.05)
    assert score["stroke_coverage"] == [0.0]
    assert score["stray_fraction"] == 1.0
    assert score["ink_fraction"] == pytest.approx(1 / 109**2)
    assert score["iou"] == 0.0
    assert score["completion"] is False


@pytest.mark.parametrize("shift_mm", [1.0, 2.0, 4.0])
def test_shift_perpendicular_to_the_strokes_scores_its_size(shift_mm):
    # 一 is one horizontal stroke: moved down by d, every point of it is d from the
    # reference. Bias: thinning an even-width band leaves the skeleton half a pixel
    # (0.25 mm) off centre.
    glyph = glyphs.load_glyph("一")
    score = metrics.score_canvas(_shift(_reference(glyph), shift_mm, 0.0), glyph, BOX)
    assert score["chamfer_mm"] == pytest.approx(shift_mm, abs=0.3)


@pytest.mark.parametrize(("down_mm", "right_mm"), [(0.0, 1.0), (0.0, 2.0), (2.83, 2.83)])
def test_shift_matches_ideal_chamfer_of_shifted_centrelines(down_mm, right_mm):
    # Independent reference: the Chamfer distance of the centreline against itself moved by
    # the same vector, brute force. For 永 it is ~0.65 d (strokes along the shift slide onto
    # themselves); the score must follow it, not the ink width.
    glyph = glyphs.load_glyph("永")
    centre = _dense_centreline_mm(glyph)
    moved = centre + [right_mm, down_mm]
    ideal = 0.5 * (_nearest_mm(centre, moved).mean() + _nearest_mm(moved, centre).mean())
    score = metrics.score_canvas(_shift(_reference(glyph), down_mm, right_mm), glyph, BOX)
    assert score["chamfer_mm"] == pytest.approx(ideal, abs=0.3)
    assert score["chamfer_mm"] > 0.5 * math.hypot(down_mm, right_mm)


def test_chamfer_grows_with_shift():
    glyph = glyphs.load_glyph("永")
    chamfers = [
        metrics.score_canvas(_shift(_reference(glyph), 0.0, d), glyph, BOX)["chamfer_mm"]
        for d in (0.0, 1.0, 2.0, 4.0)
    ]
    assert np.all(np.diff(chamfers) > 0.2)


@pytest.mark.parametrize("missing", range(5))
def test_missing_stroke_is_incomplete(missing):
    glyph = glyphs.load_glyph("永")
    score = metrics.score_canvas(_reference(_without(glyph, missing)), glyph, BOX)
    assert score["strokes_covered"] == glyph.num_strokes - 1
    assert score["stroke_coverage"][missing] < 0.8
    assert score["completion"] is False
    assert score["stray_fraction"] == 0.0


def test_stray_ink_raises_stray_fraction_and_breaks_completion():
    glyph = glyphs.load_glyph("永")
    image = _reference(glyph)
    # Stray pixels: random pixels whose centres are more than 3.5 mm from the centreline
    # by brute force (the 0.5 mm margin keeps clear of the score's own 0.13 mm error).
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, N, size=(2, 3000))
    centres_mm = (np.stack([cols, rows], 1) + 0.5) * MM_PER_PX
    far = _nearest_mm(centres_mm, _dense_centreline_mm(glyph)) > 3.5
    image[rows[far], cols[far]] = 0
    num_stray = len(set(zip(rows[far].tolist(), cols[far].tolist())))
    num_ink = int((image < 128).sum())
    assert num_stray > 500
    score = metrics.score_canvas(image, glyph, BOX)
    assert score["stray_fraction"] == pytest.approx(num_stray / num_ink)
    assert score["strokes_covered"] == 5
    assert score["completion"] is False
    # A few stray specks stay under max_stray and still complete.
    few = _reference(glyph)
    few[rows[far][:20], cols[far][:20]] = 0
    score = metrics.score_canvas(few, glyph, BOX)
    assert 0.0 < score["stray_fraction"] < 0.1
    assert score["completion"] is True


def test_a_prebuilt_glyph_reference_scores_as_a_fresh_one():
    glyph = glyphs.load_glyph("永")
    shifted = _shift(_reference(glyph), 1.0, -0.5)
    ref = metrics.glyph_reference(glyph, N, BOX)
    for image in (_reference(glyph), shifted, np.full((N, N), 255, np.uint8)):
        assert metrics.score_canvas(image, glyph, BOX, reference=ref) == metrics.score_canvas(
            image, glyph, BOX
        )
    with pytest.raises(ConfigError, match="the reference of '永' .* does not fit '一'"):
        metrics.score_canvas(shifted, glyphs.load_glyph("一"), BOX, reference=ref)
    with pytest.raises(ConfigError, match="does not fit"):
        metrics.score_canvas(shifted[:100, :100], glyph, BOX, reference=ref)
    with pytest.raises(ConfigError, match="does not fit"):
        metrics.score_canvas(shifted, glyph, BOX, metrics.ScoreConfig(stray_radius_mm=2.0), ref)


def _skeletonize_reference(mask_HxW: np.ndarray) -> np.ndarray:
    """Zhang & Suen by NumPy shifts, sub-iteration by sub-iteration, as the paper writes it."""
    image = mask_HxW.copy()
    height, width = image.shape
    while True:
        changed = False
        for lut in metrics._ZS_LUTS:
            padded = np.pad(image, 1).astype(np.uint8)
            code = np.zeros((height, width), dtype=np.uint8)
            for bit, (dr, dc) in enumerate(metrics._ZS_NEIGHBOURS):
                code |= padded[1 + dr : 1 + dr + height, 1 + dc : 1 + dc + width] << bit
            delete = image & lut[code]
            if delete.any():
                image[delete] = False
                changed = True
        if not changed:
            return image


def test_skeleton_matches_the_shift_by_shift_reference():
    rng = np.random.default_rng(0)
    glyph = glyphs.load_glyph("書")
    masks = [glyphs.render_reference(glyph, N, w) < 128 for w in (3, 5, 8)]
    masks += [rng.random((N, N)) < p for p in (0.1, 0.5, 0.9)]
    edges = np.zeros((N, N), bool)
    edges[:5], edges[:, -5:] = True, True  # ink on the border
    masks += [edges, rng.random((37, 61)) < 0.5]  # not square
    for mask in masks:
        np.testing.assert_array_equal(metrics.skeletonize(mask), _skeletonize_reference(mask))


def test_skeleton_of_a_bar_is_one_pixel_wide():
    bar = np.zeros((30, 60), dtype=bool)
    bar[10:19, 5:55] = True
    skeleton = metrics.skeletonize(bar)
    assert not (skeleton & ~bar).any()
    per_column = skeleton[:, 12:48].sum(0)
    assert np.all(per_column == 1)
    assert set(np.nonzero(skeleton[:, 12:48])[0].tolist()) <= {13, 14, 15}


def test_bad_inputs_raise_config_errors():
    glyph = glyphs.load_glyph("永")
    with pytest.raises(ConfigError, match="square"):
        metrics.score_canvas(np.full((10, 20), 255, np.uint8), glyph, BOX)
    with pytest.raises(ConfigError, match="box_size_m"):
        metrics.score_canvas(np.full((10, 10), 255, np.uint8), glyph, 0.0)
    with pytest.raises(ConfigError, match="no strokes"):
        empty = glyphs.Glyph(char="永", codepoint=ord("永"), strokes=())
        metrics.score_canvas(np.full((10, 10), 255, np.uint8), empty, BOX)
    with pytest.raises(ConfigError, match="stroke_coverage"):
        metrics.ScoreConfig(stroke_coverage=1.5)
    with pytest.raises(ConfigError, match="ink_threshold"):
        metrics.ScoreConfig(ink_threshold=0)
    with pytest.raises(ConfigError, match="cover_radius_mm"):
        metrics.ScoreConfig(cover_radius_mm=-1.0)
    with pytest.raises(ConfigError, match="max_stray"):
        metrics.ScoreConfig(max_stray=math.nan)


# --------------------------------------------------------------------------- trajectory


def _dtw_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Plain double-loop DTW carrying (total cost, pairs) along the cheapest path, in mm."""
    inf = (math.inf, 0)
    table = [[inf] * (len(b) + 1) for _ in range(len(a) + 1)]
    table[0][0] = (0.0, 0)
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            cost = 1000.0 * math.dist(a[i - 1], b[j - 1])
            best = min(table[i - 1][j - 1], table[i - 1][j], table[i][j - 1])
            table[i][j] = (best[0] + cost, best[1] + 1)
    total, pairs = table[-1][-1]
    return total / pairs


def _wiggle(num: int, seed: int) -> np.ndarray:
    """(num, 2) random-walk path, metres, ~1 mm steps."""
    return np.random.default_rng(seed).normal(scale=1e-3, size=(num, 2)).cumsum(0)


def test_dtw_of_a_path_with_itself_is_zero():
    path = _wiggle(50, 0)
    assert metrics.dtw_mm(path, path) == pytest.approx(0.0, abs=1e-12)
    # A time-warped copy (points repeated) also aligns for free.
    warped = np.repeat(path, np.random.default_rng(1).integers(1, 4, size=50), axis=0)
    assert metrics.dtw_mm(path, warped) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("shift_mm", [1.0, 2.0, 4.0])
def test_dtw_of_a_shifted_path_is_the_shift(shift_mm):
    # A straight stroke along x, moved sideways: every pairing costs at least d and the
    # diagonal costs exactly d.
    line = np.stack([np.linspace(0.0, 0.05, 80), np.zeros(80)], 1)
    moved = line + [0.0, shift_mm / 1000.0]
    assert metrics.dtw_mm(line, moved) == pytest.approx(shift_mm, rel=1e-9)


def test_dtw_matches_double_loop_reference():
    for seed, (num_a, num_b) in enumerate([(1, 1), (1, 7), (9, 1), (17, 23), (30, 12)]):
        a, b = _wiggle(num_a, 2 * seed), _wiggle(num_b, 2 * seed + 1)
        assert metrics.dtw_mm(a, b) == pytest.approx(_dtw_reference(a, b), rel=1e-9)


def test_dtw_of_episode_length_paths_matches_the_reference():
    # Paths as long as 書's episode.
    a, b = _wiggle(600, 3), _wiggle(620, 4)
    assert metrics.dtw_mm(a, b) == pytest.approx(_dtw_reference(a, b), rel=1e-9)


def test_first_departure_step_finds_the_injected_deviation():
    expert = np.stack([np.linspace(0.0, 0.08, 100), np.linspace(0.0, 0.02, 100)], 1)
    tip = expert.copy()
    tip[:, 1] += 0.004  # 4 mm off everywhere: inside the 5 mm tolerance
    assert metrics.first_departure_step(tip, expert, 0.005) == -1
    tip[37:45, 0] += 0.004  # now hypot(4, 4) = 5.66 mm off at steps 37..44
    assert metrics.first_departure_step(tip, expert, 0.005) == 37
    # Shorter than the expert: only the overlap is compared.
    assert metrics.first_departure_step(tip[:30], expert, 0.005) == -1
    # Longer than the expert: the expert stays at its last point.
    tail = expert[-1] + np.array([[0.0, 0.001]] * 5 + [[0.0, 0.006]] * 3)
    longer = np.concatenate([expert, tail])
    assert metrics.first_departure_step(longer, expert, 0.005) == 105


def test_score_trajectory_uses_pen_down_points():
    expert = np.stack([np.linspace(0.0, 0.06, 60), np.zeros(60)], 1)
    expert_down = np.zeros(60, dtype=bool)
    expert_down[10:50] = True
    tip = expert.copy()
    tip[:10, 1] += 0.02  # far off while the pen is up: departs, but costs no DTW
    score = metrics.score_trajectory(tip, expert_down, expert, expert_down)
    assert score["dtw_mm"] == pytest.approx(0.0, abs=1e-12)
    assert score["first_departure_step"] == 0
    assert score["departed"] is True
    tip[10:50, 1] += 0.002  # pen-down part 2 mm off
    score = metrics.score_trajectory(tip, expert_down, expert, expert_down)
    assert score["dtw_mm"] == pytest.approx(2.0)
    never = metrics.score_trajectory(tip, np.zeros(60, bool), expert, expert_down)
    assert math.isnan(never["dtw_mm"])
    with pytest.raises(ConfigError, match="pen-down flags"):
        metrics.score_trajectory(tip, expert_down[:-1], expert, expert_down)


# --------------------------------------------------------------------------- aggregation


def test_wilson_interval_known_values():
    lo, hi = metrics.wilson_interval(9, 10)
    assert (round(lo, 3), round(hi, 3)) == (0.596, 0.982)
    lo, hi = metrics.wilson_interval(5, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)
    # k = 0 and k = n: closed forms (0, z^2 / (n + z^2)) and (n / (n + z^2), 1).
    z2 = 1.96**2
    assert metrics.wilson_interval(0, 10) == (0.0, pytest.approx(z2 / (10 + z2)))
    assert metrics.wilson_interval(10, 10) == (pytest.approx(10 / (10 + z2)), 1.0)
    for bad in [(1, 0), (-1, 5), (6, 5)]:
        with pytest.raises(ConfigError):
            metrics.wilson_interval(*bad)


def test_aggregate():
    scores = [
        {"chamfer_mm": 1.0, "completion": True, "first_departure_step": -1, "cov": [1.0]},
        {"chamfer_mm": 2.0, "completion": False, "first_departure_step": 10, "cov": [0.0]},
        {"chamfer_mm": 6.0, "completion": True, "first_departure_step": 30, "dtw_mm": math.nan},
        {"chamfer_mm": 3.0, "completion": True, "first_departure_step": -1, "dtw_mm": 4.0},
    ]
    summary = metrics.aggregate(scores)
    assert summary["n"] == 4
    assert summary["chamfer_mm_mean"] == 3.0
    assert summary["chamfer_mm_median"] == 2.5
    assert summary["completion_rate"] == 0.75
    assert summary["completion_ci95"] == metrics.wilson_interval(3, 4)
    assert summary["first_departure_step_count"] == 2
    assert summary["first_departure_step_mean"] == 20.0
    assert summary["dtw_mm_mean"] == summary["dtw_mm_median"] == 4.0
    assert not any(key.startswith("cov") for key in summary)
    with pytest.raises(ConfigError, match="empty"):
        metrics.aggregate([])


def test_aggregate_of_real_scores():
    glyph = glyphs.load_glyph("一")
    canvases = [_reference(glyph), np.full((N, N), 255, np.uint8)]
    scores = [metrics.score_canvas(c, glyph, BOX) for c in canvases]
    summary = metrics.aggregate(scores)
    assert summary["completion_rate"] == 0.5
    assert summary["strokes_covered_mean"] == 0.5
    assert summary["iou_mean"] == pytest.approx(0.5 * scores[0]["iou"])
