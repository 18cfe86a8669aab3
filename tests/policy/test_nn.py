"""Layers of calligrax.policy.nn against NumPy references written from the equations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax.policy import nn


def randn(seed, shape, dtype=np.float32):
    """Test data from NumPy's RNG (no XLA compile per shape)."""
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def randu(seed, shape):
    return jnp.asarray(np.random.default_rng(seed).uniform(size=shape), np.float32)


def _np(x):
    return np.asarray(x, np.float64)


def conv2d_reference(x, w, b, stride):
    """TF-SAME cross-correlation by explicit loops (pad total split low = total // 2)."""
    x, w = _np(x), _np(w)
    bsz, h, wd, _ = x.shape
    k = w.shape[0]
    out_h, out_w = -(-h // stride), -(-wd // stride)
    pad_h = max((out_h - 1) * stride + k - h, 0)
    pad_w = max((out_w - 1) * stride + k - wd, 0)
    xp = np.pad(
        x, ((0, 0), (pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2), (0, 0))
    )
    out = np.zeros((bsz, out_h, out_w, w.shape[-1]))
    for i in range(out_h):
        for j in range(out_w):
            patch = xp[:, i * stride : i * stride + k, j * stride : j * stride + k, :]
            out[:, i, j] = np.einsum("bhwc,hwco->bo", patch, w)
    return out + _np(b)


def conv_transpose_reference(x, w, b):
    """Stride-2, k=4 transposed conv as a scatter: input pixel (i, j) paints the spatially
    flipped kernel onto output rows 2i-1 .. 2i+2, columns 2j-1 .. 2j+2 (clipped)."""
    x, w = _np(x), _np(w)
    bsz, h, wd, _ = x.shape
    out = np.zeros((bsz, 2 * h, 2 * wd, w.shape[-1]))
    for i in range(h):
        for j in range(wd):
            for r in range(4):
                for s in range(4):
                    y, z = 2 * i - 1 + r, 2 * j - 1 + s
                    if 0 <= y < 2 * h and 0 <= z < 2 * wd:
                        out[:, y, z] += x[:, i, j] @ w[3 - r, 3 - s]
    return out + _np(b)


def lstm_cell_reference(p, h, c, x):
    """The LSTM equations in NumPy, gates (i, f, g, o)."""

    def sigmoid(a):
        return 1.0 / (1.0 + np.exp(-a))

    a = _np(x) @ _np(p["w_x"]) + _np(h) @ _np(p["w_h"]) + _np(p["b"])
    n = h.shape[-1]
    i, f, g, o = (a[:, k * n : (k + 1) * n] for k in range(4))
    c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
    return sigmoid(o) * np.tanh(c), c


def lstm_reference(p, x_TxBxD, h, c):
    hs = []
    for t in range(x_TxBxD.shape[0]):
        h, c = lstm_cell_reference(p, h, c, x_TxBxD[t])
        hs.append(h)
    return np.stack(hs), h, c


@pytest.fixture
def keys():
    return jax.random.split(jax.random.key(0), 8)


@pytest.mark.parametrize(
    ("k", "stride", "size"), [(3, 1, 6), (3, 2, 6), (3, 2, 7), (1, 2, 5), (1, 1, 4)]
)
def test_conv2d_matches_loop_reference(keys, k, stride, size):
    params = nn.init_conv2d(keys[0], 3, 5, k)
    params["b"] = randn(1, (5,))
    x = randn(2, (2, size, size, 3))
    y = jax.jit(nn.conv2d, static_argnums=2)(params, x, stride)
    assert y.shape == (2, -(-size // stride), -(-size // stride), 5)
    np.testing.assert_allclose(y, conv2d_reference(x, params["w"], params["b"], stride), atol=1e-5)


def test_conv2d_hand_example():
    # A 3x3 image 1..9 and an all-ones 3x3 kernel: each output is the sum of the 3x3
    # neighbourhood with zero padding (corner: 1+2+4+5 = 12, centre: 45).
    x = jnp.arange(1.0, 10.0).reshape(1, 3, 3, 1)
    params = {"w": jnp.ones((3, 3, 1, 1)), "b": jnp.zeros((1,))}
    y = jax.jit(nn.conv2d)(params, x)[0, :, :, 0]
    np.testing.assert_allclose(y, [[12, 21, 16], [27, 45, 33], [24, 39, 28]])
    # Stride 2 keeps the samples at rows/cols 0 and 2 (output ceil(3/2) = 2).
    y2 = jax.jit(nn.conv2d, static_argnums=2)(params, x, 2)[0, :, :, 0]
    np.testing.assert_allclose(y2, [[12, 16], [24, 28]])


def test_conv2d_he_init_scale():
    params = nn.init_conv2d(jax.random.key(3), 64, 64, 3)
    assert params["w"].shape == (3, 3, 64, 64)
    np.testing.assert_allclose(np.std(params["w"]), np.sqrt(2 / (9 * 64)), rtol=0.05)
    np.testing.assert_array_equal(params["b"], 0)


def test_conv_transpose2d_matches_scatter_reference(keys):
    params = nn.init_conv_transpose2d(keys[0], 3, 2, 4)
    params["b"] = randn(1, (2,))
    x = randn(2, (2, 4, 5, 3))
    y = jax.jit(nn.conv_transpose2d)(params, x)
    assert y.shape == (2, 8, 10, 2)
    np.testing.assert_allclose(y, conv_transpose_reference(x, params["w"], params["b"]), atol=1e-5)


@pytest.mark.parametrize("k", [3, 4])
def test_conv_transpose2d_is_adjoint_of_strided_conv(keys, k):
    # <T x, y> = <x, C y> with C the stride-2 SAME conv whose kernel is w flipped, I/O swapped.
    w = randn(0, (k, k, 3, 2))
    zero = jnp.zeros((2,))
    x = randn(1, (2, 5, 5, 3))
    y = randn(2, (2, 10, 10, 2))
    tx = jax.jit(nn.conv_transpose2d)({"w": w, "b": zero}, x)
    w_adj = jnp.swapaxes(w[::-1, ::-1], 2, 3)
    cy = jax.jit(nn.conv2d, static_argnums=2)({"w": w_adj, "b": jnp.zeros((3,))}, y, 2)
    np.testing.assert_allclose(jnp.vdot(tx, y), jnp.vdot(x, cy), rtol=1e-4)


def test_group_norm_statistics_and_batch_independence(keys):
    x = 3.0 + 2.0 * randn(0, (3, 4, 5, 8))
    params = nn.init_group_norm(8)
    y = jax.jit(nn.group_norm, static_argnums=2)(params, x, 4)
    groups = np.asarray(y).reshape(3, 4, 5, 4, 2)
    np.testing.assert_allclose(groups.mean(axis=(1, 2, 4)), 0, atol=1e-5)
    np.testing.assert_allclose(groups.var(axis=(1, 2, 4)), 1, atol=1e-3)
    # Per sample: normalizing a sample alone gives the same as inside the batch.
    np.testing.assert_allclose(nn.group_norm(params, x[1:2], 4), y[1:2], atol=1e-6)
    # The affine part.
    params = {"scale": jnp.full((8,), 2.0), "bias": jnp.full((8,), -1.0)}
    np.testing.assert_allclose(nn.group_norm(params, x, 4), 2 * y - 1, atol=1e-5)
    assert nn.default_groups(8) == 8 and nn.default_groups(12) == 4 and nn.default_groups(3) == 1


def test_pool_and_upsample():
    x = jnp.arange(2 * 2 * 3 * 2, dtype=jnp.float32).reshape(2, 2, 3, 2)
    up = jax.jit(nn.upsample_nearest)(x)
    np.testing.assert_array_equal(up, np.repeat(np.repeat(np.asarray(x), 2, 1), 2, 2))
    np.testing.assert_allclose(nn.global_avg_pool(x), np.asarray(x).mean(axis=(1, 2)))


def test_dense_and_mlp(keys):
    params = nn.init_mlp(keys[0], (5, 7, 3))
    assert set(params) == {"dense_0", "dense_1"}
    x = randn(1, (4, 5))
    y = jax.jit(nn.mlp)(params, x)
    h = np.maximum(_np(x) @ _np(params["dense_0"]["w"]) + _np(params["dense_0"]["b"]), 0)
    np.testing.assert_allclose(y, h @ _np(params["dense_1"]["w"]), rtol=1e-5, atol=1e-6)
    assert nn.count_params(params) == 5 * 7 + 7 + 7 * 3 + 3


@pytest.mark.parametrize(
    ("cin", "cout", "stride", "proj"), [(4, 4, 1, False), (4, 8, 1, True), (4, 4, 2, True)]
)
def test_residual_block_shapes(keys, cin, cout, stride, proj):
    params = nn.init_residual_block(keys[0], cin, cout, stride)
    assert ("proj" in params) == proj
    x = randn(1, (2, 8, 8, cin))
    y = jax.jit(nn.residual_block, static_argnums=2)(params, x, stride)
    assert y.shape == (2, 8 // stride, 8 // stride, cout)
    assert np.all(np.asarray(y) >= 0)  # Ends in a ReLU.


def test_residual_block_identity_skip(keys):
    # With conv2's output zeroed (norm2 scale and bias 0) the block is relu(x).
    params = nn.init_residual_block(keys[0], 4, 4, 1)
    params["norm2"] = {"scale": jnp.zeros((4,)), "bias": jnp.zeros((4,))}
    x = randn(1, (2, 6, 6, 4))
    np.testing.assert_allclose(nn.residual_block(params, x), jax.nn.relu(x), atol=1e-6)


def test_resnet_and_fpn_shapes(keys):
    # Shapes of the 4-stage pyramid by abstract evaluation (no compile).
    channels = (4, 8, 8, 8)
    x = jax.ShapeDtypeStruct((2, 32, 32, 3), jnp.float32)
    params = jax.eval_shape(lambda k: nn.init_fpn_encoder(k, 3, channels, 6), keys[1])
    plain = jax.eval_shape(lambda k: nn.init_resnet_encoder(k, 3, channels), keys[1])
    feats = jax.eval_shape(nn.resnet_stages, params["resnet"], x)
    assert [f.shape for f in feats] == [(2, 16, 16, 4), (2, 8, 8, 8), (2, 4, 4, 8), (2, 2, 2, 8)]
    levels = jax.eval_shape(nn.fpn_levels, params, x)
    assert [p.shape for p in levels] == [(2, 16, 16, 6), (2, 8, 8, 6), (2, 4, 4, 6), (2, 2, 2, 6)]
    assert jax.eval_shape(nn.fpn_encoder, params, x).shape == (2, 4 * 6)
    assert jax.eval_shape(nn.resnet_encoder, plain, x).shape == (2, 8)


def test_fpn_encoder_pools_every_level(keys):
    params = nn.init_fpn_encoder(keys[1], 3, (4, 8), 3)
    plain = {"resnet": params["resnet"]}  # The ablation encoder on the same stages.
    x = randu(0, (2, 8, 8, 3))

    @jax.jit
    def run(params, plain, x):
        return (
            nn.resnet_stages(params["resnet"], x),
            nn.fpn_levels(params, x),
            nn.fpn_encoder(params, x),
            nn.resnet_encoder(plain, x),
        )

    feats, levels, feat, plain_feat = run(params, plain, x)
    np.testing.assert_allclose(feat[:, :3], nn.global_avg_pool(levels[0]), atol=1e-6)
    np.testing.assert_allclose(feat[:, 3:], nn.global_avg_pool(levels[1]), atol=1e-6)
    np.testing.assert_allclose(plain_feat, nn.global_avg_pool(feats[-1]), atol=1e-6)


def test_resnet_blocks_per_stage(keys):
    params = nn.init_resnet_stages(keys[0], 3, (4, 6), blocks_per_stage=2)
    assert set(params["stage_1"]) == {"block_0", "block_1"}
    assert "proj" in params["stage_1"]["block_0"] and "proj" not in params["stage_1"]["block_1"]
    feats = jax.eval_shape(nn.resnet_stages, params, jnp.ones((1, 8, 8, 3)))
    assert [f.shape for f in feats] == [(1, 4, 4, 4), (1, 2, 2, 6)]


def test_fpn_top_down_path(keys):
    # P_0 must see the top stage through the top-down path: its gradient w.r.t. the top
    # lateral is non-zero, and P_top does not depend on the finer laterals.
    params = nn.init_fpn_encoder(keys[1], 3, (4, 8), 3)
    x = randu(0, (2, 8, 8, 3))
    g0, g1 = jax.jit(
        lambda p: [jax.grad(lambda p: jnp.sum(nn.fpn_levels(p, x)[i]))(p) for i in (0, 1)]
    )(params)
    assert np.abs(g0["lateral"]["level_1"]["w"]).sum() > 0
    assert np.abs(g1["lateral"]["level_0"]["w"]).sum() == 0


def test_lstm_cell_matches_equations(keys):
    params = nn.init_lstm_cell(keys[0], 3, 5)
    assert params["w_x"].shape == (3, 20) and params["w_h"].shape == (5, 20)
    np.testing.assert_array_equal(params["b"], [0] * 5 + [1] * 5 + [0] * 10)  # forget bias 1
    h = randn(1, (2, 5))
    c = randn(2, (2, 5))
    x = randn(3, (2, 3))
    h1, c1 = jax.jit(nn.lstm_cell)(params, (h, c), x)
    h_ref, c_ref = lstm_cell_reference(params, _np(h), _np(c), x)
    np.testing.assert_allclose(h1, h_ref, atol=1e-5)
    np.testing.assert_allclose(c1, c_ref, atol=1e-5)


def test_lstm_cell_gradients(keys):
    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: a.astype(jnp.float64), nn.init_lstm_cell(keys[0], 3, 4))
        h = randn(1, (2, 4), np.float64)
        c = randn(2, (2, 4), np.float64)
        x = randn(3, (2, 3), np.float64)
        check_grads(
            jax.jit(lambda p, h, c, x: nn.lstm_cell(p, (h, c), x)),
            (params, h, c, x),
            order=1,
            modes=("rev",),
        )


@pytest.mark.parametrize("reverse", [False, True])
def test_lstm_scan_matches_python_loop(keys, reverse):
    params = nn.init_lstm_cell(keys[0], 3, 4)
    x = randn(1, (6, 2, 3))
    h0 = randn(2, (2, 4))
    c0 = randn(3, (2, 4))
    hs, (h, c) = jax.jit(nn.lstm, static_argnums=4)(params, x, h0, c0, reverse)
    x_np = _np(x)[::-1] if reverse else _np(x)
    hs_ref, h_ref, c_ref = lstm_reference(params, x_np, _np(h0), _np(c0))
    if reverse:
        hs_ref = hs_ref[::-1]
    assert hs.shape == (6, 2, 4)
    np.testing.assert_allclose(hs, hs_ref, atol=1e-5)
    np.testing.assert_allclose(h, h_ref, atol=1e-5)
    np.testing.assert_allclose(c, c_ref, atol=1e-5)


def test_bilstm_is_two_lstms_by_hand(keys):
    params = nn.init_bilstm(keys[0], 3, 4)
    x = randn(1, (5, 2, 3))
    out = jax.jit(nn.bilstm)(params, x)
    assert out.shape == (5, 2, 8)
    zeros = np.zeros((2, 4))
    fwd, _, _ = lstm_reference(params["fwd"], _np(x), zeros, zeros)
    bwd_on_reversed, _, _ = lstm_reference(params["bwd"], _np(x)[::-1], zeros, zeros)
    np.testing.assert_allclose(out[..., :4], fwd, atol=1e-5)
    np.testing.assert_allclose(out[..., 4:], bwd_on_reversed[::-1], atol=1e-5)
    # The backward output at the last step has seen only the last input.
    h_last, _ = lstm_cell_reference(params["bwd"], zeros, zeros, _np(x)[-1])
    np.testing.assert_allclose(out[-1, :, 4:], h_last, atol=1e-5)


@pytest.mark.parametrize("k, stride", [(4, 2), (3, 2), (2, 2), (6, 3), (3, 1)])
def test_conv_transpose2d_is_lax_conv_transpose(keys, k, stride):
    params = {"w": randn(0, (k, k, 3, 2)), "b": randn(1, (2,))}
    x = randn(2, (2, 4, 5, 3))
    y = jax.jit(nn.conv_transpose2d, static_argnums=2)(params, x, stride)
    want = jax.lax.conv_transpose(
        x, params["w"], (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    assert y.shape == (2, 4 * stride, 5 * stride, 2)
    np.testing.assert_allclose(y, want + params["b"], atol=1e-5)
