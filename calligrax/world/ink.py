"""Ink on paper: a pure-JAX brush model of what the pen tip leaves on the sheet.

The sheet carries an ink canvas `canvas_HxW` (float32 in [0, 1], 1 = full ink) at
`InkConfig.resolution` metres per texel covering the whole sheet. Texel (i, j) has its
centre in the paper body frame at

    x = half - (i + 0.5) * res,    y = half - (j + 0.5) * res,

so row 0 is the far edge (+x, the character's top) and column 0 the left edge (+y): the
canvas reads like the written character, and with the default writing box its central
200x200 crop is exactly the writing-box image.

Brush model: the pen rides in a sprung holder (`calligrax.world.scene`), and like a brush it
inks wider the harder it presses. Wherever the tip (`pen_nib`) touches the paper with the
compression p > `TOUCH` it inks a disc of radius r(p) = radius_min + radius_per_depth * p (capped at
radius_max). `brush_points` turns tip positions and compressions into the brush's samples
(x, y, -p): the deposit functions read a sample's -z as the press p.
A control step moves the tip along a segment; the segment is inked as the union of the
discs swept along it (depth interpolated linearly), so fast strokes leave no gaps. The
edge is anti-aliased over one texel and canvases combine with `max`, so ink never fades.

Only a `window x window` patch around the segment is touched (dynamic_slice /
dynamic_update_slice), which keeps the cost per step independent of the canvas size;
segments longer than the window minus the brush diameter are inked only inside it (at
20 Hz that is 13 mm per step, far above any writing speed). Everything here is pure JAX,
so the same functions run in the C MuJoCo run of the writing cell and inside the batched
MJX rollout.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class InkConfig:
    """Canvas geometry and brush model.

    Attributes:
      resolution: metres per texel.
      half_size: half the side of the (square) sheet, metres; the canvas covers it all.
      radius_min: ink radius at the lightest touch, metres.
      radius_per_depth: ink radius growth per metre of compression (dimensionless).
      radius_max: cap on the ink radius, metres.
      window: side of the square texel patch one segment may touch.
    """

    resolution: float = 0.0005
    half_size: float = 0.075
    radius_min: float = 0.0004
    radius_per_depth: float = 1.6
    radius_max: float = 0.004
    window: int = 48

    @property
    def size(self) -> int:
        """Canvas side in texels."""
        return int(round(2 * self.half_size / self.resolution))

    def __post_init__(self):
        if self.resolution <= 0 or self.half_size <= 0:
            raise ValueError("InkConfig: resolution and half_size must be positive")
        if self.window > self.size:
            raise ValueError(f"InkConfig: window {self.window} exceeds canvas size {self.size}")


def blank_canvas(cfg: InkConfig) -> jax.Array:
    """A clean sheet: float32 (size, size) of zeros."""
    return jnp.zeros((cfg.size, cfg.size), jnp.float32)


def ink_radius(depth: jax.Array, cfg: InkConfig) -> jax.Array:
    """Ink radius in metres for a press (the compression) in metres (0 where lifted)."""
    radius = jnp.minimum(cfg.radius_min + cfg.radius_per_depth * depth, cfg.radius_max)
    return jnp.where(depth > 0.0, radius, 0.0)


TOUCH = 1e-6
"""A compression above this (m), with the tip within `NIB_CLEARANCE` of the paper, means the
tip touches it."""
NIB_CLEARANCE = 5e-5
"""How far above the paper (m) the `pen_nib` point may be while the tip touches: a pen leaning
by a touches with the side of its round tip (radius 1 mm), 1 mm x (1 - cos a) above the point
on its axis (15 um at 10 deg). The compression alone cannot say it: accelerating the arm along
the pen presses the pen into its holder in the air too (up to 0.03 mm while the expert
writes)."""


def brush_points(nib_paper_Nx3: jax.Array, compression_N: jax.Array) -> jax.Array:
    """The brush's samples (N, 3) from tip positions (paper frame, m) and compressions (m):
    (x, y, -compression) where the tip touches the paper (`TOUCH`, `NIB_CLEARANCE`), else
    (x, y, 1), which inks nothing."""
    touching = (compression_N > TOUCH) & (nib_paper_Nx3[:, 2] <= NIB_CLEARANCE)
    z = jnp.where(touching, -compression_N, 1.0)
    return jnp.concatenate([nib_paper_Nx3[:, :2], z[:, None]], axis=1)


def texel_coords(xy_paper: jax.Array, cfg: InkConfig) -> jax.Array:
    """Paper-frame (x, y) in metres -> fractional (row, col) texel coordinates, (..., 2)."""
    row = (cfg.half_size - xy_paper[..., 0]) / cfg.resolution - 0.5
    col = (cfg.half_size - xy_paper[..., 1]) / cfg.resolution - 0.5
    return jnp.stack([row, col], axis=-1)


def deposit_segment(
    canvas_HxW: jax.Array,
    tip0_paper_3: jax.Array,
    tip1_paper_3: jax.Array,
    cfg: InkConfig,
) -> jax.Array:
    """Inks the sweep of the tip from `tip0` to `tip1` onto the canvas.

    Args:
      canvas_HxW: float32 ink canvas.
      tip0_paper_3: brush sample at the start of the segment (`brush_points`): paper-frame
        x, y (m) and z, the press as a negative number (m; >= 0: lifted, no ink).
      tip1_paper_3: tip position at the end of the segment, same frame.
      cfg: canvas and brush parameters.

    Returns:
      The updated canvas, float32 HxW.
    """
    win = cfg.window
    res = cfg.resolution
    p0, p1 = tip0_paper_3[:2], tip1_paper_3[:2]
    d0, d1 = -tip0_paper_3[2], -tip1_paper_3[2]
    # Top-left texel of the patch, centred on the segment midpoint; dynamic_slice clips it
    # into the canvas, so recompute the texel centres from the clipped start.
    mid_rc = texel_coords(0.5 * (p0 + p1), cfg)
    start = jnp.round(mid_rc - 0.5 * win).astype(jnp.int32)
    start = jnp.clip(start, 0, cfg.size - win)
    patch = jax.lax.dynamic_slice(canvas_HxW, (start[0], start[1]), (win, win))

    idx = jnp.arange(win, dtype=jnp.float32)
    x_W = cfg.half_size - (start[0] + idx + 0.5) * res  # rows -> paper x
    y_W = cfg.half_size - (start[1] + idx + 0.5) * res  # cols -> paper y
    px = x_W[:, None]
    py = y_W[None, :]
    seg = p1 - p0
    seg_len2 = jnp.dot(seg, seg)
    s = ((px - p0[0]) * seg[0] + (py - p0[1]) * seg[1]) / jnp.maximum(seg_len2, 1e-18)
    s = jnp.clip(s, 0.0, 1.0)
    dist = jnp.hypot(px - (p0[0] + s * seg[0]), py - (p0[1] + s * seg[1]))
    radius = ink_radius(d0 + s * (d1 - d0), cfg)
    # Anti-aliased coverage: 1 inside, 0 outside, linear across one texel at the edge.
    cover = jnp.clip((radius - dist) / res + 0.5, 0.0, 1.0)
    cover = jnp.where(radius > 0.0, cover, 0.0)
    patch = jnp.maximum(patch, cover.astype(canvas_HxW.dtype))
    return jax.lax.dynamic_update_slice(canvas_HxW, patch, (start[0], start[1]))


def deposit_path(canvas_HxW: jax.Array, tips_paper_Nx3: jax.Array, cfg: InkConfig) -> jax.Array:
    """Inks a polyline of N tip positions (paper frame) as N-1 segments, with `lax.scan`."""

    def body(canvas, pair):
        return deposit_segment(canvas, pair[0], pair[1], cfg), None

    pairs = jnp.stack([tips_paper_Nx3[:-1], tips_paper_Nx3[1:]], axis=1)
    canvas_HxW, _ = jax.lax.scan(body, canvas_HxW, pairs)
    return canvas_HxW


def deposit_samples(
    canvas_HxW: jax.Array,
    samples_Nx4: jax.Array,
    paper_pos_3: jax.Array,
    paper_mat_3x3: jax.Array,
    cfg: InkConfig,
) -> jax.Array:
    """Inks the path of N tip samples: world `pen_nib` xyz (m) and compression (m) each, as
    the cell, the engine and the video record them (`world_to_paper`, `brush_points`,
    `deposit_path`)."""
    paper_Nx3 = world_to_paper(samples_Nx4[:, :3], paper_pos_3, paper_mat_3x3)
    return deposit_path(canvas_HxW, brush_points(paper_Nx3, samples_Nx4[:, 3]), cfg)


def world_to_paper(
    points_world_Nx3: jax.Array, paper_pos_3: jax.Array, paper_mat_3x3: jax.Array
) -> jax.Array:
    """World points -> paper body frame (origin at the centre of the sheet's top surface)."""
    return (points_world_Nx3 - paper_pos_3) @ paper_mat_3x3


def box_image(
    canvas_HxW: np.ndarray,
    box_center_xy: tuple[float, float],
    box_size: float,
    paper_center_xy: tuple[float, float],
    cfg: InkConfig,
    size_px: int | None = None,
) -> np.ndarray:
    """The part of the canvas under the writing box as an 8-bit image, ink dark on white.

    Row 0 is the character's top (+x), column 0 its left (+y); the image covers exactly the
    writing box. When the box lies on the texel grid at the canvas resolution (the default)
    this is an exact crop; otherwise it is resampled bilinearly.

    Args:
      canvas_HxW: ink canvas (float in [0, 1]).
      box_center_xy: world (x, y) of the writing box centre, metres.
      box_size: side of the writing box, metres.
      paper_center_xy: world (x, y) of the paper body (the canvas centre), metres.
      cfg: canvas geometry.
      size_px: output side in pixels (default: box_size / resolution).

    Returns:
      uint8 (size_px, size_px): 255 = white paper, 0 = full ink.
    """
    import cv2  # noqa: PLC0415  (host-only dependency, not needed by the JAX path)

    canvas = np.asarray(canvas_HxW, np.float32)
    n = size_px or int(round(box_size / cfg.resolution))
    # Pixel centres of the box in paper-frame metres, then in fractional texel coordinates.
    frac = (np.arange(n, dtype=np.float64) + 0.5) / n
    x = box_center_xy[0] - paper_center_xy[0] + (0.5 - frac) * box_size
    y = box_center_xy[1] - paper_center_xy[1] + (0.5 - frac) * box_size
    rows = (cfg.half_size - x) / cfg.resolution - 0.5
    cols = (cfg.half_size - y) / cfg.resolution - 0.5
    map_r = np.broadcast_to(rows[:, None], (n, n)).astype(np.float32)
    map_c = np.broadcast_to(cols[None, :], (n, n)).astype(np.float32)
    ink = cv2.remap(canvas, map_c, map_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return np.round(255.0 * (1.0 - np.clip(ink, 0.0, 1.0))).astype(np.uint8)
