"""What the policy takes in: training windows, one online observation, the online window."""

from __future__ import annotations

from dataclasses import dataclass

import jax


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Batch:
    """A batch of training windows (all normalized floats; B samples, T = window steps).

    Attributes:
      image_BxTxHxWx3: the last T camera frames, oldest first, float32 in [0, 1].
      pose_BxTx7: the pen poses at those frames: normalized translation (3) + unit quat wxyz (4).
      glyph_BxGxG: the reference glyph of the target character, float32 in [0, 1], 1 = ink.
      time_BxT: seconds since the start of the demonstration / 10.
      pen_uv_Bx2: where the glimpse looks: where the last pose's tip is over the glyph, or off
        it when the pen is high (`normalize.glimpse_uv`); needed by `ModelConfig.glimpse`
        models.
      glimpse_BxGxG: the image the glimpse samples where it is not glyph_BxGxG: the guide
        cut to the stroke's next part (`ModelConfig.glimpse_ahead`); those models need it.
      aim_Bx3: where the stroke goes on from the last pose's tip (`strokes.aim`);
        `ModelConfig.aim` models need it.
      next_pose_Bx7: target, the pose at the next control step (same normalization).
      next_image_BxHxWx3: target, the next camera frame, float32 in [0, 1].
      next_pen_down_B: target, 1.0 where the pen is pressed at the next step, else 0.0.
    """

    image_BxTxHxWx3: jax.Array
    pose_BxTx7: jax.Array
    glyph_BxGxG: jax.Array
    time_BxT: jax.Array
    pen_uv_Bx2: jax.Array | None = None
    glimpse_BxGxG: jax.Array | None = None
    aim_Bx3: jax.Array | None = None
    next_pose_Bx7: jax.Array | None = None
    next_image_BxHxWx3: jax.Array | None = None
    next_pen_down_B: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Observation:
    """One control step's observation of one rollout (unbatched; vmap over rollouts).

    Attributes:
      image_HxWx3: camera frame, float32 in [0, 1].
      pose_7: pen pose, normalized translation (3) + unit quaternion wxyz (4).
      glyph_GxG: reference glyph, float32 in [0, 1], 1 = ink.
      time: scalar, seconds since the episode's start / 10.
      pen_uv_2: where the glimpse looks (`normalize.glimpse_uv`); `glimpse` models.
      glimpse_GxG: what the glimpse samples (`Batch.glimpse_BxGxG`); `glimpse_ahead` models.
      aim_3: where the stroke goes on from the tip (`Batch.aim_Bx3`); `aim` models.
    """

    image_HxWx3: jax.Array
    pose_7: jax.Array
    glyph_GxG: jax.Array
    time: jax.Array
    pen_uv_2: jax.Array | None = None
    glimpse_GxG: jax.Array | None = None
    aim_3: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class WindowState:
    """The online window of one rollout.

    Attributes:
      mu_WxZ: encoder means of the last W observations, oldest first.
      count: int32 scalar, observations seen so far (0 = empty: the next one fills every slot).
    """

    mu_WxZ: jax.Array
    count: jax.Array
