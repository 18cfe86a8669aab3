"""Normalization of the policy's inputs and outputs, saved with every checkpoint.

Pen poses are (tip translation in metres (3), unit quaternion wxyz (4)). The translation is
centred on the training demonstrations' mean and divided by one isotropic scale; the quaternion is
left as it is (already of unit scale). Images are uint8 -> float32 in [0, 1]; time is
seconds since the start of the demonstration / `time_scale`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.policy.rules import INPUT_RULES
from calligrax.task import glyphs

_BOX = glyphs.WritingBox()
"""The default writing box (also what checkpoints from before the box was saved used)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Normalization:
    """Statistics of the training data.

    Attributes:
      pose_mean_3: mean tip translation, m.
      pose_std_3: the translation scale per axis, m: one isotropic value, the in-plane spread
        of the demonstrations (floored at 1 mm).
      time_scale: seconds per unit of the policy's time input.
      press_z: mean commanded tip height of the pen-down steps, world m (None: not known);
        the lift rules and the glimpse's cut-off are heights above it. (None, not NaN:
        a static field must equal itself, or every jit call would recompile.)
      press_compression: mean measured compression of the pen-down steps, m (None: not
        known); where a pen-head policy says "pressed" it presses by feel to this compression
        (`task.press`).
      box_center_xy, box_size: the writing box of the demonstrations (`glyphs.WritingBox`),
        world m: where the reference glyph lies on the paper, for `glyph_uv`.
    """

    pose_mean_3: jax.Array
    pose_std_3: jax.Array
    time_scale: float = dataclasses.field(default=10.0, metadata=dict(static=True))
    press_z: float | None = dataclasses.field(default=None, metadata=dict(static=True))
    press_compression: float | None = dataclasses.field(default=None, metadata=dict(static=True))
    box_center_xy: tuple[float, float] = dataclasses.field(
        default=_BOX.center_xy, metadata=dict(static=True)
    )
    box_size: float = dataclasses.field(default=_BOX.size, metadata=dict(static=True))

    def to_dict(self) -> dict:
        return dict(
            pose_mean_3=np.asarray(self.pose_mean_3).tolist(),
            pose_std_3=np.asarray(self.pose_std_3).tolist(),
            time_scale=self.time_scale,
            press_z=self.press_z,
            press_compression=self.press_compression,
            box_center_xy=list(self.box_center_xy),
            box_size=self.box_size,
        )

    @classmethod
    def from_dict(cls, d: dict) -> Normalization:
        return cls(
            pose_mean_3=jnp.asarray(d["pose_mean_3"], jnp.float32),
            pose_std_3=jnp.asarray(d["pose_std_3"], jnp.float32),
            time_scale=float(d["time_scale"]),
            press_z=None if d.get("press_z") is None else float(d["press_z"]),
            press_compression=(
                None if d.get("press_compression") is None else float(d["press_compression"])
            ),
            # Checkpoints from before the box was saved used the default box.
            box_center_xy=tuple(float(v) for v in d.get("box_center_xy", _BOX.center_xy)),
            box_size=float(d.get("box_size", _BOX.size)),
        )


def fit(
    poses_Nx7: np.ndarray,
    time_scale: float = 10.0,
    targets_Nx7: np.ndarray | None = None,
    pen_down_N: np.ndarray | None = None,
    box_center_xy: tuple[float, float] = _BOX.center_xy,
    box_size: float = _BOX.size,
    compression_N: np.ndarray | None = None,
) -> Normalization:
    """Statistics of a stack of pen poses (all steps of all training demonstrations).

    `targets_Nx7` (the commanded poses) and `pen_down_N` (their pen-down flags), when given,
    set `press_z`, the mean commanded height of the pressed steps, and with `compression_N`
    (the measured compressions) `press_compression`, their mean compression.
    """
    t = np.asarray(poses_Nx7, np.float64)[:, :3]
    # One isotropic scale from the in-plane spread (the writing, ~25 mm): the height's spread
    # is dominated by the approach from the home pose (~90 mm) and would make the millimetres
    # that decide pen-down and pen-up nearly invisible to the loss.
    scale = max(float(np.sqrt(t[:, :2].var(axis=0).mean())), 1e-3)
    press_z = press_compression = None
    if targets_Nx7 is not None and pen_down_N is not None and np.any(pen_down_N):
        down = np.asarray(pen_down_N, bool)
        press_z = float(np.asarray(targets_Nx7, np.float64)[down, 2].mean())
        if compression_N is not None:
            press_compression = float(np.asarray(compression_N, np.float64)[down].mean())
    return Normalization(
        pose_mean_3=jnp.asarray(t.mean(axis=0), jnp.float32),
        pose_std_3=jnp.full(3, scale, jnp.float32),
        time_scale=time_scale,
        press_z=press_z,
        press_compression=press_compression,
        box_center_xy=(float(box_center_xy[0]), float(box_center_xy[1])),
        box_size=float(box_size),
    )


def pose_in(norm: Normalization, pose_x7: jax.Array) -> jax.Array:
    """World pen pose(s) (..., 7) -> the policy's normalized pose."""
    t = (pose_x7[..., :3] - norm.pose_mean_3) / norm.pose_std_3
    return jnp.concatenate([t, pose_x7[..., 3:]], axis=-1)


def pose_out(norm: Normalization, pose_x7: jax.Array) -> jax.Array:
    """The policy's normalized pose(s) (..., 7) -> world pen pose (m, unit quaternion)."""
    t = pose_x7[..., :3] * norm.pose_std_3 + norm.pose_mean_3
    return jnp.concatenate([t, pose_x7[..., 3:]], axis=-1)


def image_in(image_uint8: jax.Array) -> jax.Array:
    """uint8 RGB image(s) -> float32 in [0, 1]."""
    return image_uint8.astype(jnp.float32) / 255.0


def time_in(norm: Normalization, seconds: jax.Array) -> jax.Array:
    """Seconds since the start of the episode -> the policy's time input."""
    return jnp.asarray(seconds, jnp.float32) / norm.time_scale


def glyph_uv(norm: Normalization, pose_n_x7: jax.Array) -> jax.Array:
    """Normalized pen pose(s) (..., 7) -> where the tip is over the reference glyph, (..., 2).

    (u, v) as fractions of the glyph image: u = column / width (0 = the character's left,
    world +y side of the box), v = row / height (0 = the character's top, world +x side),
    the convention of `glyphs.WritingBox` and `glyphs.render_reference`; outside [0, 1] the
    tip is off the box.
    """
    xy = pose_out(norm, pose_n_x7)[..., :2]
    u = 0.5 - (xy[..., 1] - norm.box_center_xy[1]) / norm.box_size
    v = 0.5 - (xy[..., 0] - norm.box_center_xy[0]) / norm.box_size
    return jnp.stack([u, v], axis=-1)


def glyph_xy(norm: Normalization, uv_x2: jax.Array) -> jax.Array:
    """Glyph (u, v), fractions of the glyph image -> world (x, y) over the writing box, m
    (..., 2): the inverse of `glyph_uv`."""
    x = norm.box_center_xy[0] + (0.5 - uv_x2[..., 1]) * norm.box_size
    y = norm.box_center_xy[1] + (0.5 - uv_x2[..., 0]) * norm.box_size
    return jnp.stack([x, y], axis=-1)


def glimpse_uv(norm: Normalization, pose_n_x7: jax.Array) -> jax.Array:
    """Where the glimpse looks, (..., 2): `glyph_uv`, or off the glyph while the pen is more
    than `INPUT_RULES.glimpse_max_height` above `press_z` (docs/decisions.md#glimpse-max-height).
    Without a known `press_z` the glimpse always looks."""
    uv = glyph_uv(norm, pose_n_x7)
    if norm.press_z is None:
        return uv
    z = pose_out(norm, pose_n_x7)[..., 2:3]
    return jnp.where(
        z > norm.press_z + INPUT_RULES.glimpse_max_height, jnp.full_like(uv, -10.0), uv
    )
