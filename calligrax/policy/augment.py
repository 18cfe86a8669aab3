"""Training-time data augmentation, on the device, inside the jitted train step.

The paper's two augmentations (its ablations show both matter for closed-loop success):

- Pose: Gaussian noise on the window's input poses, not on the target: a small noise per
  frame (the tracking jitter) and one offset shared by every frame of the window (the drift
  of a closed loop; docs/decisions.md#pose-drift).
- Image: a random shift (pad by edge replication, random crop; Kostrikov et al., 2020, DrQ) and
  colour jitter of brightness, hue and saturation, against camera and lighting changes between
  recording and inference. Per sample, one shift and one colour transform are drawn and
  applied to every frame of its window AND to its target next image: one camera and one
  lighting per episode, and the image decoder predicts the next frame that camera would see.

Colour jitter is one 3x3 matrix per sample, in YIQ space: brightness scales RGB by b,
saturation scales the chroma (I, Q) by s (the same as torchvision's blend with the luma
grey), hue rotates (I, Q) by 2*pi*h. Ranges as torchvision's ColorJitter: b in [1 - B, 1 + B],
s in [1 - S, 1 + S], h in [-H, H] turns. The result is clipped to [0, 1].
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.errors import ConfigError
from calligrax.policy import nn
from calligrax.policy.inputs import Batch

# RGB -> YIQ (NTSC 1953); Y is the Rec. 601 luma.
RGB_TO_YIQ = np.array(
    [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float64
)
YIQ_TO_RGB = np.linalg.inv(RGB_TO_YIQ)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation ranges and switches.

    Attributes:
      pose_noise_std: std of the per-frame noise on the window's translations, normalized
        units (one unit is `normalize.Normalization.pose_std_3`, ~20 mm).
      pose_drift_std: std of the in-plane (x, y) offset shared by all frames of a window,
        normalized units.
      pose_drift_z_std: the same for the height, smaller (docs/decisions.md#pose-drift-z).
      quat_noise_std: std of the noise on the window's quaternion components before
        renormalizing (a rotation of about 2 * this per axis, in radians).
      image_shift_px: maximum shift, pixels, each axis (uniform integer in [-n, n]).
      brightness: B, brightness factor in [1 - B, 1 + B].
      hue: H, hue rotation in [-H, H] turns (<= 0.5).
      saturation: S, saturation factor in [1 - S, 1 + S].
      pose: apply the pose noise.
      image: apply the shift and the colour jitter.
    """

    pose_noise_std: float = 0.02
    pose_drift_std: float = 0.15
    pose_drift_z_std: float = 0.02
    quat_noise_std: float = 0.01
    image_shift_px: int = 4
    brightness: float = 0.2
    hue: float = 0.05
    saturation: float = 0.2
    pose: bool = True
    image: bool = True

    def __post_init__(self):
        for name in (
            "pose_noise_std",
            "pose_drift_std",
            "pose_drift_z_std",
            "quat_noise_std",
            "image_shift_px",
            "brightness",
            "hue",
            "saturation",
        ):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"AugmentConfig.{name}={getattr(self, name)}: must be >= 0")
        if self.brightness > 1 or self.saturation > 1 or self.hue > 0.5:
            raise ConfigError(
                f"AugmentConfig brightness={self.brightness}, saturation={self.saturation}, "
                f"hue={self.hue}: need brightness <= 1, saturation <= 1, hue <= 0.5"
            )


def noisy_poses(
    key: jax.Array,
    pose_BxTx7: jax.Array,
    trans_std: float,
    quat_std: float,
    drift_std=0.0,
    drift_z_std=0.0,
):
    """Adds Gaussian noise to windows of poses; the quaternion is renormalized to unit length.

    Translations get per-frame noise of std `trans_std` plus one offset per window (shared
    over T) of std `drift_std` in x and y and `drift_z_std` in z; quaternion components get
    per-frame noise of std `quat_std`.
    """
    k_t, k_q, k_d = jax.random.split(key, 3)
    b, t = pose_BxTx7.shape[:2]
    drift_Bx1x3 = jnp.asarray([drift_std, drift_std, drift_z_std]) * nn.normal(k_d, (b, 1, 3))
    trans = pose_BxTx7[..., :3] + trans_std * nn.normal(k_t, (b, t, 3)) + drift_Bx1x3
    quat = pose_BxTx7[..., 3:] + quat_std * nn.normal(k_q, (b, t, 4))
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    return jnp.concatenate([trans, quat], axis=-1).astype(pose_BxTx7.dtype)


def shift_images(images_NxHxWxC: jax.Array, shift_2: jax.Array, pad: int) -> jax.Array:
    """Shifts a stack of images by whole pixels, edge-replicating at the borders.

    Args:
      images_NxHxWxC: the frames of one sample (all shifted alike).
      shift_2: int (dy, dx), each in [-pad, pad]: the content moves dy rows down, dx columns
        right, i.e. out[i, j] = in[clip(i - dy), clip(j - dx)].
      pad: the padding (the maximum shift).

    Returns:
      The shifted images, same shape.
    """
    n, h, w, c = images_NxHxWxC.shape
    padded = jnp.pad(images_NxHxWxC, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    start = (0, pad - shift_2[0], pad - shift_2[1], 0)
    return jax.lax.dynamic_slice(padded, start, (n, h, w, c))


def color_matrix(brightness: jax.Array, saturation: jax.Array, hue_turns: jax.Array):
    """The 3x3 RGB -> RGB matrix of one colour jitter (see the module docstring)."""
    angle = 2.0 * jnp.pi * hue_turns
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    chroma = saturation * jnp.array([[cos, -sin], [sin, cos]])
    yiq = jnp.zeros((3, 3)).at[0, 0].set(1.0).at[1:, 1:].set(chroma)
    return brightness * (
        jnp.asarray(YIQ_TO_RGB, jnp.float32) @ yiq @ jnp.asarray(RGB_TO_YIQ, jnp.float32)
    )


def mix_colours(frames_BxTxHxWx3: jax.Array, m_Bx3x3: jax.Array) -> jax.Array:
    """out[..., d] = sum_c m[b, d, c] * frames[b, ..., c]: each sample's colour matrix.

    Three broadcast multiply-adds, which XLA fuses; the same einsum is a 3-wide contraction,
    about 15x slower on the CPU (docs/decisions.md#subpixel-upsampling).
    """
    m = m_Bx3x3[:, None, None, None]  # B x 1 x 1 x 1 x 3 (d) x 3 (c)
    return sum(frames_BxTxHxWx3[..., c : c + 1] * m[..., c] for c in range(3))


def augment(key: jax.Array, cfg: AugmentConfig, batch: Batch) -> Batch:
    """Augments a training batch (pure, jit- and vmap-friendly).

    Args:
      key: PRNG key (split here into one key per augmentation).
      cfg: ranges and switches.
      batch: the batch; next_image_BxHxWx3, when set, gets its sample's image transform.

    Returns:
      The augmented batch (glyph, time and next pose unchanged).
    """
    k_pose, k_shift, k_bright, k_sat, k_hue = jax.random.split(key, 5)
    changes = {}
    if cfg.pose:
        changes["pose_BxTx7"] = noisy_poses(
            k_pose,
            batch.pose_BxTx7,
            cfg.pose_noise_std,
            cfg.quat_noise_std,
            cfg.pose_drift_std,
            cfg.pose_drift_z_std,
        )
    if cfg.image:
        b, t = batch.image_BxTxHxWx3.shape[:2]
        frames = batch.image_BxTxHxWx3
        has_target = batch.next_image_BxHxWx3 is not None
        if has_target:
            frames = jnp.concatenate([frames, batch.next_image_BxHxWx3[:, None]], axis=1)
        if cfg.image_shift_px > 0:
            p = cfg.image_shift_px
            shift_Bx2 = jax.random.randint(k_shift, (2 * b,), -p, p + 1).reshape(b, 2)
            frames = jax.vmap(shift_images, in_axes=(0, 0, None))(frames, shift_Bx2, p)
        bright_B = nn.uniform(k_bright, (b,), 1 - cfg.brightness, 1 + cfg.brightness)
        sat_B = nn.uniform(k_sat, (b,), 1 - cfg.saturation, 1 + cfg.saturation)
        hue_B = nn.uniform(k_hue, (b,), -cfg.hue, cfg.hue)
        m_Bx3x3 = jax.vmap(color_matrix)(bright_B, sat_B, hue_B)
        frames = jnp.clip(mix_colours(frames, m_Bx3x3), 0.0, 1.0)
        frames = frames.astype(batch.image_BxTxHxWx3.dtype)
        changes["image_BxTxHxWx3"] = frames[:, :t]
        if has_target:
            changes["next_image_BxHxWx3"] = frames[:, t]
    return dataclasses.replace(batch, **changes)
