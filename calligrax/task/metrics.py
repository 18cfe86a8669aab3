"""Scores for a written character: the ink against KanjiVG, the tip path against the expert.

Everything here is NumPy/OpenCV on the host; it runs once per episode after the rollout.

Canvas scores (`score_canvas`)
------------------------------
The input is the writing-box image (`calligrax.world.ink.box_image`): uint8 (N, N), 255 white,
0 full ink, row 0 the character's top, column 0 its left. The 109x109 KanjiVG box fills the
image, so pixel (row r, column c) has its centre at KanjiVG (u, v) = ((c + 0.5), (r + 0.5))
* 109 / N, and a pixel is `box_size_m / N` wide (0.5 mm for the default 0.1 m, N = 200).

- Ink: the pixels darker than `ScoreConfig.ink_threshold` (value < threshold).
- Reference centrelines: the KanjiVG strokes resampled by arc length to at most a quarter
  pixel between samples, so every stroke is weighted by its length, not by how KanjiVG's
  sampling happened to fall.
- Distances: Euclidean, in mm. From a centreline sample to the ink, the exact distance
  transform of the ink pixel centres (`cv2.distanceTransform`), interpolated bilinearly at
  the sample. From an ink pixel to the centrelines, a distance transform of the samples
  drawn on a 5x finer grid. Both are within ~0.27 px (0.13 mm at 0.5 mm pixels) of the
  distance to the true curve: 0.125 px from the sample spacing, 0.14 px from the fine grid.
- `stroke_coverage`: per stroke, the fraction of its centreline samples that have ink
  within `cover_radius_mm` (default 2 mm). A stroke is covered when its fraction is
  >= `stroke_coverage` (default 0.8); `strokes_covered` counts them, and
  `stroke_coverage_mean` is the mean fraction over strokes.
- `stray_fraction`: the fraction of ink pixels farther than `stray_radius_mm` (default 3 mm)
  from every reference centreline; 0 when there is no ink.
- `completion`: every stroke covered and `stray_fraction <= max_stray` (default 0.1).
  With 4.5 mm ink the defaults leave 0.75 mm between the ink's edge and the stray radius:
  the reference moved sideways by 1.5 mm still completes (stray 0.06), by 2 mm it does not
  (0.13); perfectly placed ink wider than 6 mm is partly stray (0.13 at 7 mm: incomplete).
- `chamfer_mm`: symmetric Chamfer distance between the ink's *skeleton* and the reference
  centrelines: the mean of the two directed mean nearest-neighbour distances, in mm. The
  skeleton is the ink thinned to one-pixel-wide lines (Zhang-Suen); where thinning leaves
  nothing (only specks of 2x2 pixels or less), the ink pixels themselves are used. With no
  ink at all it is the box diagonal (141.4 mm for the 0.1 m box), a finite worst case so
  that means over episodes stay finite.
  Why the skeleton and not the ink pixels: a band of ink of width w around the right
  centreline is on average w / 4 from it (1.1 mm at 4.5 mm), and a band shifted sideways by
  d barely moves that mean until d exceeds w / 2, so the ink-pixel distance mixes stroke
  width into stroke placement and hardly sees small misplacements. The skeleton distance
  is ~0.2 mm for the reference rendering itself (the skeleton's one-pixel quantisation)
  and grows with a shift d like the ideal Chamfer distance of the shifted centrelines.
  That ideal is d for strokes perpendicular to the shift but d |sin(angle)| in general
  (a stroke along the shift slides onto itself), about 0.65 d for 永 shifted along a
  row or diagonal.
- `iou`: intersection over union of the ink and the reference rendering
  (`glyphs.render_reference` at `reference_width_mm`, default 4.5 mm, the expert's typical
  ink width, thresholded at `ink_threshold` like the ink). 0 for a blank canvas.
- `ink_fraction`: ink pixels / N^2, the share of the writing box that is inked.

Trajectory scores (`score_trajectory`)
--------------------------------------
Tip paths are world xy in metres, one row per 20 Hz control step, with pen-down flags.

- `dtw_mm`: mean dynamic-time-warping alignment cost, in mm, between the pen-down points of
  the closed-loop tip and of the expert (pen-up points dropped, the pen-down stretches
  concatenated in time order). Steps (1, 0), (0, 1), (1, 1), Euclidean point cost; the mean
  is the total cost of the optimal alignment divided by the number of aligned pairs on it,
  so a path shifted rigidly by d perpendicular to its motion scores exactly d. NaN when
  either path has no pen-down point.
- `first_departure_step`: the first control step t at which the closed-loop tip is farther
  than `leave_tol_mm` (default 5 mm) from the expert's tip at the same step t, pen up or
  down (both start together from the same reset). Past the end of the expert's path the
  expert is taken to stay at its last point. -1 when the tip never departs.
- `departed`: `first_departure_step >= 0`.

Aggregation (`aggregate`)
-------------------------
Over a list of score dicts (canvas and trajectory scores, possibly merged): for each scalar
numeric field, `<name>_mean` and `<name>_median` over the dicts that have it, NaN values
left out; fields ending in `_step` use -1 for "never", and their statistics are over the
episodes where it happened (`<name>_count` says how many). For each bool field,
`<name>_rate` and the 95% Wilson score interval `<name>_ci95 = (lo, hi)`; `n` is the number
of dicts. Lists (the per-stroke coverage) are skipped.

`wilson_interval(k, n, z)` is the Wilson score interval for k successes in n trials:
(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), p = k/n; e.g. 9/10 gives
(0.596, 0.982).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from calligrax.errors import ConfigError
from calligrax.task import glyphs

# Centreline samples per pixel side: a quarter pixel between samples keeps the arc-length
# weighting even and the nearest-sample distance within 0.125 px of the true centreline.
_SAMPLES_PER_PX = 4.0

# Oversampling of the grid the centreline samples are drawn on for the ink -> reference
# distance transform.
_FINE = 5


@dataclass(frozen=True)
class ScoreConfig:
    """Thresholds of the canvas and trajectory scores (see the module docstring).

    Attributes:
        ink_threshold: a pixel is ink when its value is below this (0 ink .. 255 paper).
        cover_radius_mm: a centreline sample is covered when ink lies within this, mm.
        stroke_coverage: fraction of a stroke's samples that must be covered, in (0, 1].
        stray_radius_mm: ink farther than this from every centreline is stray, mm.
        max_stray: completion needs a stray fraction of at most this, in [0, 1].
        reference_width_mm: stroke width of the reference rendering for the IoU, mm.
        leave_tol_mm: tip-to-expert distance that counts as departing, mm.
    """

    ink_threshold: int = 128
    cover_radius_mm: float = 2.0
    stroke_coverage: float = 0.8
    stray_radius_mm: float = 3.0
    max_stray: float = 0.1
    reference_width_mm: float = 4.5
    leave_tol_mm: float = 5.0

    def __post_init__(self) -> None:
        if (
            isinstance(self.ink_threshold, bool)
            or not isinstance(self.ink_threshold, int | np.integer)
            or not 1 <= self.ink_threshold <= 255
        ):
            raise ConfigError(
                f"ScoreConfig.ink_threshold must be an integer in [1, 255], "
                f"got {self.ink_threshold!r}"
            )
        for name in ("cover_radius_mm", "stray_radius_mm", "reference_width_mm", "leave_tol_mm"):
            value = getattr(self, name)
            if not _is_number(value) or not value > 0:
                raise ConfigError(
                    f"ScoreConfig.{name} must be a positive finite length in mm, got {value!r}"
                )
        if not _is_number(self.stroke_coverage) or not 0 < self.stroke_coverage <= 1:
            raise ConfigError(
                f"ScoreConfig.stroke_coverage must be a fraction in (0, 1], "
                f"got {self.stroke_coverage!r}"
            )
        if not _is_number(self.max_stray) or not 0 <= self.max_stray <= 1:
            raise ConfigError(
                f"ScoreConfig.max_stray must be a fraction in [0, 1], got {self.max_stray!r}"
            )


def _is_number(value: object) -> bool:
    return (
        isinstance(value, int | float | np.integer | np.floating)
        and not isinstance(value, bool)
        and math.isfinite(value)
    )


# --------------------------------------------------------------------------- canvas


def _centrelines_px(glyph: glyphs.Glyph, size_px: int) -> list[np.ndarray]:
    """Per stroke, (M, 2) float64 centreline samples (column, row) in continuous pixel units.

    Pixel (r, c) spans [c, c + 1] x [r, r + 1], so its centre is at (c + 0.5, r + 0.5).
    """
    scale = size_px / glyphs.KANJIVG_SIZE
    strokes = []
    for stroke in glyph.strokes:
        points = np.asarray(stroke.points_Nx2, dtype=np.float64) * scale
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        count = max(2, math.ceil(arc[-1] * _SAMPLES_PER_PX) + 1)
        s = np.linspace(0.0, arc[-1], count)
        strokes.append(
            np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], 1)
        )
    return strokes


def _distance_to_mask(mask_HxW: np.ndarray) -> np.ndarray:
    """(H, W) float32 Euclidean distance of each pixel centre to the nearest True pixel, px."""
    background = np.where(mask_HxW, 0, 255).astype(np.uint8)
    return cv2.distanceTransform(background, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _sample_bilinear(field_HxW: np.ndarray, points_Mx2: np.ndarray) -> np.ndarray:
    """`field` interpolated bilinearly at continuous pixel points (column, row); (M,) float64.

    Pixel centres sit at half-integers; points beyond the outermost centres take the edge value.
    """
    height, width = field_HxW.shape
    col = np.clip(points_Mx2[:, 0] - 0.5, 0.0, width - 1.0)
    row = np.clip(points_Mx2[:, 1] - 0.5, 0.0, height - 1.0)
    c0 = (
        np.minimum(np.floor(col).astype(np.int64), width - 2)
        if width > 1
        else np.zeros_like(col, np.int64)
    )
    r0 = (
        np.minimum(np.floor(row).astype(np.int64), height - 2)
        if height > 1
        else np.zeros_like(row, np.int64)
    )
    c1 = np.minimum(c0 + 1, width - 1)
    r1 = np.minimum(r0 + 1, height - 1)
    fc, fr = col - c0, row - r0
    field = field_HxW.astype(np.float64)
    top = field[r0, c0] * (1 - fc) + field[r0, c1] * fc
    bottom = field[r1, c0] * (1 - fc) + field[r1, c1] * fc
    return top * (1 - fr) + bottom * fr


def _distance_to_points(points_Mx2: np.ndarray, size_px: int) -> np.ndarray:
    """(N, N) float32 distance of each pixel centre to the nearest of the points, px."""
    fine_px = size_px * _FINE
    cells = np.clip(np.floor(points_Mx2 * _FINE).astype(np.int64), 0, fine_px - 1)
    marks = np.zeros((fine_px, fine_px), dtype=bool)
    marks[cells[:, 1], cells[:, 0]] = True
    fine = _distance_to_mask(marks) / _FINE
    # With an odd FINE, fine pixel c * FINE + FINE // 2 has its centre on coarse pixel c's.
    centre = _FINE // 2
    return fine[centre::_FINE, centre::_FINE]


def _zhang_suen_lut(first: bool) -> np.ndarray:
    """(256,) bool: delete a pixel with this 8-neighbour code in the given sub-iteration.

    Bit k of the code is neighbour P(k + 2) of Zhang & Suen (1984): P2 north, then
    clockwise P3 north-east ... P9 north-west.
    """
    lut = np.zeros(256, dtype=bool)
    for code in range(256):
        p = [(code >> k) & 1 for k in range(8)]  # p[0] = P2 ... p[7] = P9
        count = sum(p)
        transitions = sum(p[k] == 0 and p[(k + 1) % 8] == 1 for k in range(8))
        p2, p4, p6, p8 = p[0], p[2], p[4], p[6]
        if first:
            side = p2 * p4 * p6 == 0 and p4 * p6 * p8 == 0
        else:
            side = p2 * p4 * p8 == 0 and p2 * p6 * p8 == 0
        lut[code] = 2 <= count <= 6 and transitions == 1 and side
    return lut


_ZS_LUTS = (_zhang_suen_lut(True), _zhang_suen_lut(False))
_ZS_LUTS_U8 = tuple(lut.astype(np.uint8) for lut in _ZS_LUTS)

# (row offset, column offset) of P2 ... P9.
_ZS_NEIGHBOURS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
# filter2D's correlation with it gives each pixel's 8-neighbour code (bit k: neighbour k).
_ZS_CODE_KERNEL = np.zeros((3, 3), np.float32)
for _bit, (_dr, _dc) in enumerate(_ZS_NEIGHBOURS):
    _ZS_CODE_KERNEL[1 + _dr, 1 + _dc] = 1 << _bit


def skeletonize(mask_HxW: np.ndarray) -> np.ndarray:
    """Thins a binary image to one-pixel-wide lines (Zhang & Suen 1984).

    Args:
        mask_HxW: (H, W) bool foreground.

    Returns:
        (H, W) bool skeleton, a subset of the mask. Blobs of 2x2 pixels or less vanish.
    """
    # OpenCV throughout (the neighbour code by filter2D, the rule by LUT): 4x NumPy's shifts,
    # and it releases the GIL for the scoring threads.
    image = np.ascontiguousarray(mask_HxW, dtype=bool).astype(np.uint8)
    while True:
        changed = False
        for lut in _ZS_LUTS_U8:
            code = cv2.filter2D(image, cv2.CV_8U, _ZS_CODE_KERNEL, borderType=cv2.BORDER_CONSTANT)
            delete = cv2.bitwise_and(cv2.LUT(code, lut), image)
            if cv2.countNonZero(delete):
                image = cv2.subtract(image, delete)
                changed = True
        if not changed:
            return image.astype(bool)


def _check_image(box_image_NxN: np.ndarray) -> np.ndarray:
    image = np.asarray(box_image_NxN)
    if image.ndim != 2 or image.shape[0] != image.shape[1] or image.shape[0] < 1:
        raise ConfigError(
            f"box_image_NxN must be a square 2-D writing-box image, got shape {image.shape}"
        )
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise ConfigError(
            f"box_image_NxN must hold 0..255 grey values (uint8), got dtype {image.dtype}"
        )
    return image


@dataclass(frozen=True)
class GlyphReference:
    """What a canvas is scored against, for one glyph, image size, box and config (built once
    for all of a character's episodes: docs/decisions.md#one-rollout).

    Attributes:
      char: the character.
      size_px: the writing-box image side N.
      box_size_m: the box side, m.
      cfg: the thresholds it was built with.
      samples_Mx2: the strokes' centreline samples (column, row), continuous px.
      bounds_S1: sample index where each stroke starts, and M.
      to_reference_NxN: each pixel centre's distance to the nearest sample, mm.
      reference_NxN: bool, the reference glyph drawn `cfg.reference_width_mm` wide.
    """

    char: str
    size_px: int
    box_size_m: float
    cfg: ScoreConfig
    samples_Mx2: np.ndarray
    bounds_S1: np.ndarray
    to_reference_NxN: np.ndarray
    reference_NxN: np.ndarray


def glyph_reference(
    glyph: glyphs.Glyph, size_px: int, box_size_m: float = 0.1, cfg: ScoreConfig = ScoreConfig()
) -> GlyphReference:
    """The glyph-only part of `score_canvas` for N x N writing-box images."""
    if not _is_number(box_size_m) or not box_size_m > 0:
        raise ConfigError(
            f"box_size_m must be a positive finite length in metres, got {box_size_m!r}"
        )
    if glyph.num_strokes == 0:
        raise ConfigError(f"glyph {glyph.char!r} has no strokes to score against")
    mm_per_px = 1000.0 * box_size_m / size_px
    strokes = _centrelines_px(glyph, size_px)
    samples = np.concatenate(strokes)
    width_units = cfg.reference_width_mm / (1000.0 * box_size_m) * glyphs.KANJIVG_SIZE
    return GlyphReference(
        char=glyph.char,
        size_px=size_px,
        box_size_m=float(box_size_m),
        cfg=cfg,
        samples_Mx2=samples,
        bounds_S1=np.cumsum([0] + [len(s) for s in strokes]),
        to_reference_NxN=_distance_to_points(samples, size_px) * mm_per_px,
        reference_NxN=glyphs.render_reference(glyph, size_px, width_units) < cfg.ink_threshold,
    )


def score_canvas(
    box_image_NxN: np.ndarray,
    glyph: glyphs.Glyph,
    box_size_m: float = 0.1,
    cfg: ScoreConfig = ScoreConfig(),
    reference: GlyphReference | None = None,
) -> dict:
    """Scores the ink in the writing box against the KanjiVG reference.

    Args:
        box_image_NxN: (N, N) uint8 writing-box image, 255 paper, 0 full ink
            (`calligrax.world.ink.box_image`).
        glyph: the character that should have been written.
        box_size_m: side of the writing box, metres (sets the mm per pixel).
        cfg: thresholds.
        reference: `glyph_reference(glyph, N, box_size_m, cfg)`, when already built.

    Returns:
        A dict (definitions in the module docstring): `stroke_coverage` (list of S floats),
        `stroke_coverage_mean`, `strokes_covered` (int), `num_strokes` (int), `completion`
        (bool), `chamfer_mm`, `iou`, `stray_fraction`, `ink_fraction` (floats).

    Raises:
        ConfigError: the image is not square 2-D, the box size is not positive, or the
            glyph has no strokes.
    """
    image = _check_image(box_image_NxN)
    size_px = image.shape[0]
    if reference is None:
        reference = glyph_reference(glyph, size_px, box_size_m, cfg)
    elif (reference.char, reference.size_px, reference.box_size_m, reference.cfg) != (
        glyph.char, size_px, float(box_size_m), cfg,
    ):  # fmt: skip
        raise ConfigError(
            f"the reference of {reference.char!r} ({reference.size_px} px, "
            f"{reference.box_size_m} m, {reference.cfg}) does not fit {glyph.char!r} "
            f"({size_px} px, {box_size_m} m, {cfg})"
        )
    mm_per_px = 1000.0 * box_size_m / size_px

    ink = image < cfg.ink_threshold
    num_ink = int(ink.sum())
    samples, bounds = reference.samples_Mx2, reference.bounds_S1

    if num_ink:
        to_ink = _sample_bilinear(_distance_to_mask(ink), samples) * mm_per_px
    else:
        to_ink = np.full(len(samples), np.inf)
    covered = to_ink <= cfg.cover_radius_mm
    coverage = [float(covered[a:b].mean()) for a, b in zip(bounds[:-1], bounds[1:])]
    strokes_covered = sum(c >= cfg.stroke_coverage for c in coverage)

    to_reference = reference.to_reference_NxN
    stray = float((to_reference[ink] > cfg.stray_radius_mm).mean()) if num_ink else 0.0

    if num_ink:
        skeleton = skeletonize(ink)
        if not skeleton.any():
            skeleton = ink
        to_skeleton = _sample_bilinear(_distance_to_mask(skeleton), samples) * mm_per_px
        chamfer = 0.5 * (float(to_skeleton.mean()) + float(to_reference[skeleton].mean()))
    else:
        chamfer = math.sqrt(2.0) * 1000.0 * box_size_m

    union = int((reference.reference_NxN | ink).sum())
    iou = float((reference.reference_NxN & ink).sum()) / union if union else 0.0

    return {
        "stroke_coverage": coverage,
        "stroke_coverage_mean": float(np.mean(coverage)),
        "strokes_covered": int(strokes_covered),
        "num_strokes": glyph.num_strokes,
        "completion": bool(strokes_covered == glyph.num_strokes and stray <= cfg.max_stray),
        "chamfer_mm": chamfer,
        "iou": iou,
        "stray_fraction": stray,
        "ink_fraction": num_ink / image.size,
    }


# --------------------------------------------------------------------------- trajectory


def _check_path(path: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(path, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ConfigError(f"{name} must be a (T, 2) array of tip xy in metres, got {array.shape}")
    if not np.isfinite(array).all():
        raise ConfigError(f"{name} holds non-finite tip positions")
    return array


def dtw_mm(a_Tx2: np.ndarray, b_Sx2: np.ndarray) -> float:
    """Mean dynamic-time-warping alignment cost between two tip paths.

    Args:
        a_Tx2: (T, 2) tip xy, metres, T >= 1.
        b_Sx2: (S, 2) tip xy, metres, S >= 1.

    Returns:
        Total Euclidean cost of the optimal alignment (steps (1,0), (0,1), (1,1)) divided by
        the number of aligned pairs on it, mm.

    Raises:
        ConfigError: a path is not (T >= 1, 2) or holds non-finite values.
    """
    a = _check_path(a_Tx2, "a_Tx2")
    b = _check_path(b_Sx2, "b_Sx2")
    if len(a) == 0 or len(b) == 0:
        raise ConfigError(f"dtw_mm needs non-empty paths, got {len(a)} and {len(b)} points")
    cost_TxS = 1000.0 * np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    num_a, num_b = cost_TxS.shape
    total_TxS = np.empty_like(cost_TxS)
    total_TxS[0] = np.cumsum(cost_TxS[0])
    for i in range(1, num_a):
        # Row i enters at some column k from row i-1 (vertically from (i-1, k) or diagonally
        # from (i-1, k-1)) and then runs right to j, so
        # D[i, j] = min_{k <= j} (enter_k + sum_{t=k..j} c[i, t]) = C[j] + cummin(enter_k - C[k-1])
        # with C the running sum of row i: one vectorized pass instead of a loop over j.
        above = total_TxS[i - 1]
        enter = above.copy()
        enter[1:] = np.minimum(above[1:], above[:-1])
        running = np.cumsum(cost_TxS[i])
        total_TxS[i] = running + np.minimum.accumulate(enter - (running - cost_TxS[i]))
    # Walk the optimal alignment back to count its pairs (ties go diagonal).
    i, j, pairs = num_a - 1, num_b - 1, 1
    while i > 0 or j > 0:
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            diagonal, up, left = total_TxS[i - 1, j - 1], total_TxS[i - 1, j], total_TxS[i, j - 1]
            if diagonal <= up and diagonal <= left:
                i, j = i - 1, j - 1
            elif up <= left:
                i -= 1
            else:
                j -= 1
        pairs += 1
    return float(total_TxS[-1, -1]) / pairs


def first_departure_step(tip_Tx2: np.ndarray, expert_Tx2: np.ndarray, tol_m: float) -> int:
    """First control step at which the tip is farther than `tol_m` from the expert's tip.

    Compared at the same time index; past the end of the expert's path the expert is taken
    to stay at its last point.

    Args:
        tip_Tx2: (T, 2) closed-loop tip xy, metres.
        expert_Tx2: (T', 2) expert tip xy, metres, T' >= 1.
        tol_m: distance tolerance, metres.

    Returns:
        The step index, or -1 when the tip never departs.

    Raises:
        ConfigError: bad shapes, an empty expert path or a non-positive tolerance.
    """
    tip = _check_path(tip_Tx2, "tip_Tx2")
    expert = _check_path(expert_Tx2, "expert_Tx2")
    if len(expert) == 0:
        raise ConfigError("expert_Tx2 must hold at least one point")
    if not _is_number(tol_m) or not tol_m > 0:
        raise ConfigError(f"tol_m must be a positive finite distance in metres, got {tol_m!r}")
    index = np.minimum(np.arange(len(tip)), len(expert) - 1)
    far = np.linalg.norm(tip - expert[index], axis=1) > tol_m
    return int(np.argmax(far)) if far.any() else -1


def score_trajectory(
    tip_Tx2: np.ndarray,
    down_T: np.ndarray,
    expert_Tx2: np.ndarray,
    expert_down_T: np.ndarray,
    cfg: ScoreConfig = ScoreConfig(),
) -> dict:
    """Scores the closed-loop tip path against the expert's.

    Args:
        tip_Tx2: (T, 2) closed-loop tip xy per control step, metres.
        down_T: (T,) bool, pen down (touching the paper) per step.
        expert_Tx2: (T', 2) expert tip xy per control step, metres.
        expert_down_T: (T',) bool, the expert's pen-down flags.
        cfg: thresholds (`leave_tol_mm`).

    Returns:
        `dtw_mm` (float, NaN when either has no pen-down point), `first_departure_step`
        (int, -1 when never) and `departed` (bool).

    Raises:
        ConfigError: shapes that do not match.
    """
    tip = _check_path(tip_Tx2, "tip_Tx2")
    expert = _check_path(expert_Tx2, "expert_Tx2")
    down = np.asarray(down_T, dtype=bool)
    expert_down = np.asarray(expert_down_T, dtype=bool)
    if down.shape != (len(tip),) or expert_down.shape != (len(expert),):
        raise ConfigError(
            f"pen-down flags must have one entry per step: tip {tip.shape} with down "
            f"{down.shape}, expert {expert.shape} with down {expert_down.shape}"
        )
    if down.any() and expert_down.any():
        dtw = dtw_mm(tip[down], expert[expert_down])
    else:
        dtw = math.nan
    step = first_departure_step(tip, expert, cfg.leave_tol_mm / 1000.0)
    return {"dtw_mm": dtw, "first_departure_step": step, "departed": step >= 0}


# --------------------------------------------------------------------------- aggregation


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Args:
        successes: number of successes k, 0 <= k <= n.
        n: number of trials, >= 1.
        z: standard-normal quantile (1.96 for 95%).

    Returns:
        (lo, hi) in [0, 1].

    Raises:
        ConfigError: n < 1, k outside [0, n] or z not positive.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ConfigError(f"wilson_interval needs n >= 1 trials, got {n!r}")
    if not 0 <= successes <= n:
        raise ConfigError(f"wilson_interval needs 0 <= successes <= n = {n}, got {successes!r}")
    if not _is_number(z) or not z > 0:
        raise ConfigError(f"wilson_interval needs a positive z, got {z!r}")
    p = successes / n
    z2 = z * z
    denominator = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denominator
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def aggregate(scores: list[dict]) -> dict:
    """Summarizes per-episode score dicts (rules in the module docstring).

    Args:
        scores: dicts from `score_canvas` and/or `score_trajectory` (possibly merged).

    Returns:
        `n`, and per scalar numeric field `<name>_mean` / `<name>_median` (plus
        `<name>_count` for `_step` fields), per bool field `<name>_rate` and
        `<name>_ci95` = (lo, hi).

    Raises:
        ConfigError: an empty list.
    """
    if not scores:
        raise ConfigError("aggregate needs at least one score dict, got an empty list")
    names = list(dict.fromkeys(name for score in scores for name in score))
    summary: dict = {"n": len(scores)}
    for name in names:
        values = [score[name] for score in scores if name in score]
        if all(isinstance(v, bool | np.bool_) for v in values):
            hits = sum(bool(v) for v in values)
            summary[f"{name}_rate"] = hits / len(values)
            summary[f"{name}_ci95"] = wilson_interval(hits, len(values))
        elif all(_is_scalar(v) for v in values):
            array = np.asarray(values, dtype=np.float64)
            if name.endswith("_step"):
                array = array[array >= 0]
                summary[f"{name}_count"] = int(array.size)
            array = array[~np.isnan(array)]
            summary[f"{name}_mean"] = float(array.mean()) if array.size else math.nan
            summary[f"{name}_median"] = float(np.median(array)) if array.size else math.nan
    return summary


def _is_scalar(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )
