"""Data augmentation of calligrax.policy.augment: switches, geometry, colour, jit and vmap."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax.errors import ConfigError
from calligrax.policy import augment
from calligrax.policy.inputs import Batch

OFF = augment.AugmentConfig(pose=False, image=False)
SHIFT_ONLY = augment.AugmentConfig(pose=False, brightness=0.0, hue=0.0, saturation=0.0)
jit_augment = jax.jit(augment.augment, static_argnums=1)


def make_batch(seed=0, b=3, t=2, s=12):
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=(b, t, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    arrays = dict(
        image_BxTxHxWx3=rng.uniform(0.2, 0.8, size=(b, t, s, s, 3)),
        pose_BxTx7=np.concatenate([rng.normal(size=(b, t, 3)), quat], -1),
        glyph_BxGxG=rng.uniform(size=(b, 8, 8)),
        time_BxT=rng.uniform(size=(b, t)),
        next_pose_Bx7=rng.normal(size=(b, 7)),
        next_image_BxHxWx3=rng.uniform(0.2, 0.8, size=(b, s, s, 3)),
    )
    return Batch(**{k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()})


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_default_shapes_dtypes_and_ranges():
    batch = make_batch()
    out = jit_augment(jax.random.key(0), augment.AugmentConfig(), batch)
    for name in (
        "image_BxTxHxWx3",
        "pose_BxTx7",
        "glyph_BxGxG",
        "time_BxT",
        "next_pose_Bx7",
        "next_image_BxHxWx3",
    ):
        got, want = getattr(out, name), getattr(batch, name)
        assert got.shape == want.shape and got.dtype == want.dtype, name
    images = np.asarray(out.image_BxTxHxWx3)
    assert images.min() >= 0 and images.max() <= 1
    assert not np.allclose(images, batch.image_BxTxHxWx3)
    np.testing.assert_allclose(np.linalg.norm(out.pose_BxTx7[..., 3:], axis=-1), 1, atol=1e-6)
    # Targets and conditioning untouched.
    np.testing.assert_array_equal(out.next_pose_Bx7, batch.next_pose_Bx7)
    np.testing.assert_array_equal(out.glyph_BxGxG, batch.glyph_BxGxG)
    np.testing.assert_array_equal(out.time_BxT, batch.time_BxT)


def test_off_is_identity():
    batch = make_batch()
    assert _leaves_equal(jit_augment(jax.random.key(1), OFF, batch), batch)


def test_pose_only_changes_window_poses():
    batch = make_batch()
    cfg = dataclasses.replace(
        OFF, pose=True, pose_noise_std=0.1, pose_drift_std=0.0, quat_noise_std=0.0
    )
    out = jit_augment(jax.random.key(2), cfg, batch)
    np.testing.assert_array_equal(out.image_BxTxHxWx3, batch.image_BxTxHxWx3)
    np.testing.assert_array_equal(out.next_image_BxHxWx3, batch.next_image_BxHxWx3)
    noise = np.asarray(out.pose_BxTx7 - batch.pose_BxTx7)
    np.testing.assert_allclose(noise[..., 3:], 0, atol=1e-6)  # quat_noise_std = 0
    assert 0.03 < noise[..., :3].std() < 0.2


def test_pose_drift_is_one_offset_per_window():
    batch = make_batch(b=2000, t=3, s=2)
    cfg = dataclasses.replace(
        OFF,
        pose=True,
        pose_noise_std=0.0,
        pose_drift_std=0.3,
        pose_drift_z_std=0.05,
        quat_noise_std=0.0,
    )
    noise_BxTx3 = np.asarray(jit_augment(jax.random.key(3), cfg, batch).pose_BxTx7)[..., :3]
    noise_BxTx3 = noise_BxTx3 - np.asarray(batch.pose_BxTx7)[..., :3]
    # The same offset on every frame of a sample (the window's motion is kept) ...
    np.testing.assert_allclose(
        noise_BxTx3, np.broadcast_to(noise_BxTx3[:, :1], noise_BxTx3.shape), atol=1e-6
    )
    # ... and independent offsets across samples and axes: N(0, 0.3^2) in x and y, N(0, 0.05^2)
    # in the height.
    offsets = noise_BxTx3[:, 0]
    np.testing.assert_allclose(offsets.std(axis=0), [0.3, 0.3, 0.05], rtol=0.05)
    assert np.all(np.abs(offsets.mean(axis=0)) < 0.02)
    assert abs(np.corrcoef(offsets.T)[0, 1]) < 0.08


def test_shift_images_moves_content():
    image = np.zeros((1, 8, 8, 1), np.float32)
    image[0, 3, 4] = 1.0
    out = jax.jit(augment.shift_images, static_argnums=2)(jnp.asarray(image), jnp.array([2, -3]), 4)
    assert np.argwhere(np.asarray(out)[0, :, :, 0] == 1).tolist() == [[5, 1]]
    # Edge replication: a ramp shifted right repeats its first column.
    ramp = jnp.tile(jnp.arange(8.0)[None, None, :, None], (1, 8, 1, 1))
    shifted = augment.shift_images(ramp, jnp.array([0, 2]), 4)
    np.testing.assert_array_equal(shifted[0, 0, :, 0], [0, 0, 0, 1, 2, 3, 4, 5])


def test_shift_is_the_same_for_all_frames_of_a_sample():
    rng = np.random.default_rng(3)
    frame = rng.uniform(size=(4, 1, 12, 12, 3)).astype(np.float32)
    images = jnp.asarray(np.repeat(frame, 3, axis=1))  # 3 identical frames per sample
    batch = dataclasses.replace(
        make_batch(b=4, t=3), image_BxTxHxWx3=images, next_image_BxHxWx3=images[:, 0]
    )
    out = jit_augment(jax.random.key(4), SHIFT_ONLY, batch)
    found = []
    for b in range(4):
        np.testing.assert_allclose(out.image_BxTxHxWx3[b, 1], out.image_BxTxHxWx3[b, 0], atol=1e-6)
        np.testing.assert_allclose(out.next_image_BxHxWx3[b], out.image_BxTxHxWx3[b, 0], atol=1e-6)
        # The result is the input shifted by some (dy, dx) in [-4, 4]^2.
        matches = [
            (dy, dx)
            for dy in range(-4, 5)
            for dx in range(-4, 5)
            if np.allclose(
                augment.shift_images(jnp.asarray(frame[b]), jnp.array([dy, dx]), 4),
                out.image_BxTxHxWx3[b, :1],
                atol=1e-6,
            )
        ]
        assert len(matches) == 1
        found.append(matches[0])
    assert len(set(found)) > 1  # Per-sample shifts.


def test_brightness_scales_and_changes_mean():
    batch = make_batch(b=8)
    cfg = augment.AugmentConfig(
        pose=False, image_shift_px=0, brightness=0.5, hue=0.0, saturation=0.0
    )
    out = jit_augment(jax.random.key(5), cfg, batch)
    ratio = np.asarray(out.image_BxTxHxWx3 / batch.image_BxTxHxWx3)
    per_sample = ratio.reshape(8, -1)
    # One factor per sample (unclipped: inputs in [0.2, 0.8], factors in [0.5, 1.5] -> <= 1.2;
    # compare where no clipping happened).
    unclipped = np.asarray(out.image_BxTxHxWx3).reshape(8, -1) < 1.0
    for b in range(8):
        f = per_sample[b][unclipped[b]]
        np.testing.assert_allclose(f, f[0], rtol=1e-5)
        assert 0.5 <= f[0] <= 1.5
    means = np.asarray(out.image_BxTxHxWx3).reshape(8, -1).mean(axis=1)
    before = np.asarray(batch.image_BxTxHxWx3).reshape(8, -1).mean(axis=1)
    assert np.abs(means - before).max() > 0.05


def test_color_matrix_properties():
    np.testing.assert_allclose(augment.color_matrix(1.0, 1.0, 0.0), np.eye(3), atol=1e-6)
    grey = jnp.array([0.4, 0.4, 0.4])
    rgb = jnp.array([0.9, 0.2, 0.1])
    m = augment.color_matrix(1.0, 0.7, 0.1)
    np.testing.assert_allclose(m @ grey, grey, atol=1e-6)  # Hue and saturation keep greys.
    luma = np.asarray(augment.RGB_TO_YIQ[0], np.float32)
    np.testing.assert_allclose(luma @ (m @ rgb), luma @ rgb, atol=1e-6)  # and the luma.
    assert not np.allclose(m @ rgb, rgb, atol=0.05)
    # Saturation 0 gives the luma grey; brightness scales.
    np.testing.assert_allclose(
        augment.color_matrix(1.0, 0.0, 0.0) @ rgb, [luma @ rgb] * 3, atol=1e-6
    )
    np.testing.assert_allclose(augment.color_matrix(1.5, 1.0, 0.0) @ rgb, 1.5 * rgb, atol=1e-6)
    # A half turn of hue maps the chroma (I, Q) to its negative.
    to_yiq = np.asarray(augment.RGB_TO_YIQ, np.float32)
    yiq = to_yiq @ (augment.color_matrix(1.0, 1.0, 0.5) @ rgb)
    np.testing.assert_allclose(yiq, (to_yiq @ rgb) * np.array([1, -1, -1]), atol=1e-5)


def test_vmap_over_keys_and_determinism():
    batch = make_batch()
    cfg = augment.AugmentConfig()
    keys = jax.random.split(jax.random.key(6), 2)
    outs = jax.jit(jax.vmap(augment.augment, in_axes=(0, None, None)), static_argnums=1)(
        keys, cfg, batch
    )
    assert outs.image_BxTxHxWx3.shape == (2, *batch.image_BxTxHxWx3.shape)
    single = jit_augment(keys[1], cfg, batch)
    np.testing.assert_allclose(outs.image_BxTxHxWx3[1], single.image_BxTxHxWx3, atol=1e-6)
    assert not np.allclose(outs.image_BxTxHxWx3[0], outs.image_BxTxHxWx3[1])


def test_config_validation():
    with pytest.raises(ConfigError, match="brightness"):
        augment.AugmentConfig(brightness=-0.1)
    with pytest.raises(ConfigError, match="hue"):
        augment.AugmentConfig(hue=0.7)


def test_mix_colours_is_each_samples_matrix_times_each_pixel():
    frames = jax.random.uniform(jax.random.key(0), (2, 3, 4, 5, 3))
    m = jax.random.normal(jax.random.key(1), (2, 3, 3))
    np.testing.assert_allclose(
        jax.jit(augment.mix_colours)(frames, m),
        np.einsum("btijc,bdc->btijd", np.asarray(frames), np.asarray(m)),
        atol=1e-6,
    )
