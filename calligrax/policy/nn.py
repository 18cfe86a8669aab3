"""Pure-JAX neural-network layers as init/apply function pairs.

Every layer is a pair `init_<layer>(key, ...) -> params` and `<layer>(params, x, ...) -> y`.
Parameters are nested dicts of jnp arrays (pytrees, one key per leaf). Everything that is not
an array (strides, group counts, whether a block has a projection) is static: a Python argument,
a fixed convention (every ResNet stage halves the resolution), the dict's keys or the arrays'
shapes, all known at trace time, so every apply function jits.

Layouts: images NHWC (`x_BxHxWxC`), conv kernels HWIO, sequences time-major (`x_TxBxD`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

Params = dict
_CONV_DIMS = ("NHWC", "HWIO", "NHWC")


def count_params(params) -> int:
    """Total number of scalars in a parameter pytree."""
    return sum(int(x.size) for x in jax.tree.leaves(params))


def normal(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
    """`jax.random.normal(key, shape)`, drawn flat and reshaped: the same values, bit for bit
    (the threefry counter is the flat index), but XLA:CPU (jax 0.10) compiles a draw of a small
    multi-dimensional shape ~10x slower (about 4 s for (3, 3, 4, 8), measured) than a 1-D one."""
    return jax.random.normal(key, (math.prod(shape),), dtype).reshape(shape)


def uniform(
    key: jax.Array, shape: tuple[int, ...], minval=0.0, maxval=1.0, dtype=jnp.float32
) -> jax.Array:
    """`jax.random.uniform`, drawn flat and reshaped (see `normal` for why)."""
    return jax.random.uniform(key, (math.prod(shape),), dtype, minval, maxval).reshape(shape)


def he_normal(key: jax.Array, shape: tuple[int, ...], fan_in: int, scale: float = 1.0):
    """He (Kaiming) normal init: std = scale * sqrt(2 / fan_in), right for ReLU layers."""
    return scale * math.sqrt(2.0 / fan_in) * normal(key, shape)


def orthogonal(key: jax.Array, n: int) -> jax.Array:
    """A uniformly random n x n orthogonal matrix (QR of a Gaussian, signs fixed by diag(R))."""
    q, r = jnp.linalg.qr(normal(key, (n, n)))
    return q * jnp.sign(jnp.diagonal(r))


# --------------------------------------------------------------------------------------------
# Convolutions.


def init_conv2d(
    key: jax.Array, in_ch: int, out_ch: int, kernel_size: int = 3, scale: float = 1.0
) -> Params:
    """A 2-D convolution: He-normal HWIO kernel `w` (k x k x in x out), zero bias `b` (out,)."""
    fan_in = kernel_size * kernel_size * in_ch
    return {
        "w": he_normal(key, (kernel_size, kernel_size, in_ch, out_ch), fan_in, scale),
        "b": jnp.zeros((out_ch,), jnp.float32),
    }


def conv2d(params: Params, x_BxHxWxC: jax.Array, stride: int = 1) -> jax.Array:
    """Cross-correlation with SAME padding (TensorFlow convention: extra pad at the end).

    Args:
      params: from `init_conv2d`.
      x_BxHxWxC: input feature map.
      stride: spatial stride.

    Returns:
      y_BxH'xW'xO with H' = ceil(H / stride), W' = ceil(W / stride).
    """
    w = params["w"]
    if w.shape[:2] == (1, 1):
        # The same op as a strided slice + dot: XLA's CPU convolution is 2-4x slower for 1x1
        # kernels (forward + backward, measured), and 1x1 convs are the projections and laterals.
        return x_BxHxWxC[:, ::stride, ::stride] @ w[0, 0] + params["b"]
    y = jax.lax.conv_general_dilated(
        x_BxHxWxC, w, (stride, stride), "SAME", dimension_numbers=_CONV_DIMS
    )
    return y + params["b"]


def init_conv_transpose2d(
    key: jax.Array, in_ch: int, out_ch: int, kernel_size: int = 4, scale: float = 1.0
) -> Params:
    """A transposed (fractionally strided) convolution, HWIO kernel `w` (k x k x in x out).

    The default k = 4 is a multiple of the stride 2, so every output pixel gets the same number
    of kernel taps (avoids the checkerboard of k = 3). Fan-in for He init is k*k*in / stride^2:
    only that many taps meet a non-zero (undilated) input pixel.
    """
    fan_in = kernel_size * kernel_size * in_ch // 4
    return {
        "w": he_normal(key, (kernel_size, kernel_size, in_ch, out_ch), fan_in, scale),
        "b": jnp.zeros((out_ch,), jnp.float32),
    }


def conv_transpose2d(params: Params, x_BxHxWxC: jax.Array, stride: int = 2) -> jax.Array:
    """Upsampling by `stride` with a learned kernel: `lax.conv_transpose(..., "SAME")`, computed
    sub-pixel (docs/decisions.md#subpixel-upsampling).

    The op is `lax.conv_transpose` with the default `transpose_kernel=False`: the kernel is
    used as is, HWIO with I = our input channels, on the input dilated by `stride` and padded
    so that the output is exactly stride * H. It is the transpose (the VJP with respect to the
    input) of a stride-s SAME `conv2d` whose kernel is this one spatially flipped with I and O
    swapped; `transpose_kernel=True` would do that flip for us, which for a learned kernel only
    reparameterizes the same family (tests check the adjoint identity). The default k = 4 is a
    multiple of the stride 2, so every output pixel gets the same number of kernel taps (no
    checkerboard as with k = 3).

    Computed as one stride-1 convolution of the undilated input whose stride^2 * O output
    channels are the output's phases, then depth-to-space: output row s*i + a takes the taps
    k of the dilated form with (a + k - pad) divisible by s, from input row i + (a + k - pad)/s.

    Args:
      params: from `init_conv_transpose2d`.
      x_BxHxWxC: input feature map.
      stride: upsampling factor.

    Returns:
      y_Bx(sH)x(sW)xO.
    """
    w = params["w"]
    k, s = w.shape[0], stride
    i_ch, o_ch = w.shape[2], w.shape[3]
    pad = k - 1 if s > k - 1 else -(-(k + s - 2) // 2)  # lax.conv_transpose's SAME, before
    offsets = [(a + t - pad) // s for a in range(s) for t in range(k) if (a + t - pad) % s == 0]
    lo, hi = min(offsets), max(offsets)
    # taps[d - lo, a]: the kernel index feeding phase a from input offset d (k: none, a zero).
    taps = np.full((hi - lo + 1, s), k)
    for d in range(lo, hi + 1):
        for a in range(s):
            t = s * d + pad - a
            if 0 <= t < k:
                taps[d - lo, a] = t
    w_ext = jnp.pad(w, ((0, 1), (0, 1), (0, 0), (0, 0)))
    w_sub = w_ext[taps[:, :, None, None], taps[None, None, :, :]]  # (n, s, n, s, I, O)
    n = hi - lo + 1
    w_sub = w_sub.transpose(0, 2, 4, 1, 3, 5).reshape(n, n, i_ch, s * s * o_ch)
    y = jax.lax.conv_general_dilated(
        x_BxHxWxC, w_sub, (1, 1), ((-lo, hi), (-lo, hi)), dimension_numbers=_CONV_DIMS
    )
    b, h, wd = y.shape[:3]
    y = y.reshape(b, h, wd, s, s, o_ch).transpose(0, 1, 3, 2, 4, 5).reshape(b, s * h, s * wd, o_ch)
    return y + params["b"]


# --------------------------------------------------------------------------------------------
# Normalization, pooling, resampling.


def default_groups(channels: int) -> int:
    """GroupNorm group count: up to 8 groups, always a divisor of `channels`."""
    return math.gcd(channels, 8)


def init_group_norm(channels: int) -> Params:
    """GroupNorm affine parameters: `scale` ones (C,), `bias` zeros (C,)."""
    return {
        "scale": jnp.ones((channels,), jnp.float32),
        "bias": jnp.zeros((channels,), jnp.float32),
    }


def group_norm(
    params: Params, x_BxHxWxC: jax.Array, num_groups: int | None = None, eps: float = 1e-5
) -> jax.Array:
    """Group normalization (Wu & He, 2018) over (H, W, C / groups) per sample and group.

    GroupNorm rather than BatchNorm: the statistics are per sample, so the network computes the
    same function in training (batches of windows) and in closed-loop inference (one step of
    one rollout, or a vmap over seeds), and there are no running averages to carry in the
    parameters or to get out of sync with them.

    Args:
      params: from `init_group_norm(C)`.
      x_BxHxWxC: input feature map.
      num_groups: number of groups, must divide C (default `default_groups(C)`).
      eps: variance floor.

    Returns:
      The normalized, scaled and shifted feature map, same shape.
    """
    b, h, w, c = x_BxHxWxC.shape
    g = default_groups(c) if num_groups is None else num_groups

    def group_mean(v_BxC):
        # Per-channel means -> their group average, broadcast back to every channel.
        v_BxG = jnp.mean(v_BxC.reshape(b, g, c // g), axis=-1)
        return jnp.repeat(v_BxG, c // g, axis=1)[:, None, None, :]

    # Statistics as reductions over the spatial axes with the channels kept minor, then a
    # (tiny) average over each group's channels: XLA:CPU reduces NHWC over (H, W) far faster
    # than over a (H, W, C/G) split of the channel axis (a third of the default policy's train
    # step, measured, before this). Two passes (mean, then the centred square), not
    # E[x^2] - E[x]^2, which cancels catastrophically when |mean| >> std.
    mean = group_mean(jnp.mean(x_BxHxWxC, axis=(1, 2)))
    centred = x_BxHxWxC - mean
    var = group_mean(jnp.mean(jnp.square(centred), axis=(1, 2)))
    return centred * (jax.lax.rsqrt(var + eps) * params["scale"]) + params["bias"]


def global_avg_pool(x_BxHxWxC: jax.Array) -> jax.Array:
    """Mean over the spatial axes -> x_BxC."""
    return jnp.mean(x_BxHxWxC, axis=(1, 2))


def upsample_nearest(x_BxHxWxC: jax.Array, factor: int = 2) -> jax.Array:
    """Nearest-neighbour upsampling -> x_Bx(fH)x(fW)xC (each pixel copied f x f times)."""
    b, h, w, c = x_BxHxWxC.shape
    x = jnp.broadcast_to(x_BxHxWxC[:, :, None, :, None, :], (b, h, factor, w, factor, c))
    return x.reshape(b, h * factor, w * factor, c)


# --------------------------------------------------------------------------------------------
# Dense layers.


def init_dense(key: jax.Array, in_dim: int, out_dim: int, scale: float = 1.0) -> Params:
    """A dense layer: He-normal `w` (in x out), zero bias `b` (out,)."""
    return {
        "w": he_normal(key, (in_dim, out_dim), in_dim, scale),
        "b": jnp.zeros((out_dim,), jnp.float32),
    }


def dense(params: Params, x_BxD: jax.Array) -> jax.Array:
    """y = x @ w + b over the last axis (any leading axes)."""
    return x_BxD @ params["w"] + params["b"]


def init_mlp(key: jax.Array, sizes: tuple[int, ...], last_scale: float = 1.0) -> Params:
    """An MLP with layer widths `sizes` = (in, hidden..., out): `{"dense_i": ...}`.

    `last_scale` shrinks the last layer's init (e.g. so a residual head starts near zero).
    """
    keys = jax.random.split(key, len(sizes) - 1)
    n = len(sizes) - 1
    return {
        f"dense_{i}": init_dense(keys[i], sizes[i], sizes[i + 1], last_scale if i == n - 1 else 1.0)
        for i in range(n)
    }


def mlp(
    params: Params, x_BxD: jax.Array, activation: Callable[[jax.Array], jax.Array] = jax.nn.relu
) -> jax.Array:
    """Dense layers with `activation` between them (none after the last)."""
    n = len(params)
    for i in range(n):
        x_BxD = dense(params[f"dense_{i}"], x_BxD)
        if i < n - 1:
            x_BxD = activation(x_BxD)
    return x_BxD


# --------------------------------------------------------------------------------------------
# Residual networks and the feature pyramid.


def init_residual_block(key: jax.Array, in_ch: int, out_ch: int, stride: int = 1) -> Params:
    """A basic ResNet block (He et al., 2016): two 3x3 convs, each followed by GroupNorm.

    A 1x1 projection (+ GroupNorm) on the skip path is created when the shape changes
    (stride != 1 or in_ch != out_ch); `residual_block` sees it as the "proj" key.
    """
    k1, k2, k3 = jax.random.split(key, 3)
    params = {
        "conv1": init_conv2d(k1, in_ch, out_ch, 3),
        "norm1": init_group_norm(out_ch),
        "conv2": init_conv2d(k2, out_ch, out_ch, 3),
        "norm2": init_group_norm(out_ch),
    }
    if stride != 1 or in_ch != out_ch:
        params["proj"] = init_conv2d(k3, in_ch, out_ch, 1)
        params["proj_norm"] = init_group_norm(out_ch)
    return params


def residual_block(params: Params, x_BxHxWxC: jax.Array, stride: int = 1) -> jax.Array:
    """relu(norm2(conv2(relu(norm1(conv1(x, stride))))) + skip(x)).

    Args:
      params: from `init_residual_block` (with "proj" iff it was made for a shape change).
      x_BxHxWxC: input feature map.
      stride: stride of conv1 and of the projection.

    Returns:
      y_BxH'xW'xO, H' = ceil(H / stride).
    """
    y = jax.nn.relu(group_norm(params["norm1"], conv2d(params["conv1"], x_BxHxWxC, stride)))
    y = group_norm(params["norm2"], conv2d(params["conv2"], y))
    if "proj" in params:
        skip = group_norm(params["proj_norm"], conv2d(params["proj"], x_BxHxWxC, stride))
    else:
        skip = x_BxHxWxC
    return jax.nn.relu(y + skip)


def init_resnet_stages(
    key: jax.Array, in_ch: int, channels: tuple[int, ...], blocks_per_stage: int = 1
) -> Params:
    """ResNet stages `{"stage_i": {"block_j": ...}}`; stage i outputs channels[i] at stride 2^(i+1).

    The first block of every stage has stride 2 (stage 0 works on the input image directly,
    there is no separate stem), the others stride 1.
    """
    params = {}
    stage_keys = jax.random.split(key, len(channels))
    prev = in_ch
    for i, ch in enumerate(channels):
        block_keys = jax.random.split(stage_keys[i], blocks_per_stage)
        params[f"stage_{i}"] = {
            f"block_{j}": init_residual_block(
                block_keys[j], prev if j == 0 else ch, ch, 2 if j == 0 else 1
            )
            for j in range(blocks_per_stage)
        }
        prev = ch
    return params


def resnet_stages(params: Params, x_BxHxWxC: jax.Array) -> list[jax.Array]:
    """Runs the stages; returns every stage's output [C_0 at stride 2, C_1 at stride 4, ...]."""
    feats = []
    x = x_BxHxWxC
    for i in range(len(params)):
        stage = params[f"stage_{i}"]
        for j in range(len(stage)):
            x = residual_block(stage[f"block_{j}"], x, 2 if j == 0 else 1)
        feats.append(x)
    return feats


def init_fpn_encoder(
    key: jax.Array,
    in_ch: int,
    channels: tuple[int, ...],
    fpn_channels: int,
    blocks_per_stage: int = 1,
) -> Params:
    """The residual feature-pyramid encoder: ResNet stages + FPN laterals and smoothing convs."""
    k_res, k_lat, k_smooth = jax.random.split(key, 3)
    n = len(channels)
    lat_keys = jax.random.split(k_lat, n)
    smooth_keys = jax.random.split(k_smooth, n)
    return {
        "resnet": init_resnet_stages(k_res, in_ch, channels, blocks_per_stage),
        "lateral": {
            f"level_{i}": init_conv2d(lat_keys[i], c, fpn_channels, 1)
            for i, c in enumerate(channels)
        },
        "smooth": {
            f"level_{i}": init_conv2d(smooth_keys[i], fpn_channels, fpn_channels, 3)
            for i in range(n)
        },
    }


def fpn_levels(params: Params, x_BxHxWxC: jax.Array) -> list[jax.Array]:
    """The pyramid P_0..P_{n-1} (Lin et al., 2017), P_i at stride 2^(i+1) with fpn_channels.

    Top-down: P_top = lateral(C_top); P_i = lateral(C_i) + upsample_nearest(P_{i+1}); then a
    3x3 smoothing conv on every level (against the aliasing of the nearest upsampling), with a
    ReLU: the levels are average-pooled next, and the pool of a linear conv is (up to the
    borders) just a linear map of the pooled input, which would make the smoothing a no-op.
    """
    feats = resnet_stages(params["resnet"], x_BxHxWxC)
    n = len(feats)
    merged = [None] * n
    top = None
    for i in reversed(range(n)):
        lat = conv2d(params["lateral"][f"level_{i}"], feats[i])
        top = lat if top is None else lat + upsample_nearest(top, 2)
        merged[i] = top
    return [jax.nn.relu(conv2d(params["smooth"][f"level_{i}"], merged[i])) for i in range(n)]


def fpn_encoder(params: Params, x_BxHxWxC: jax.Array) -> jax.Array:
    """Image -> feat_Bx(n*fpn_channels): global average pool of EVERY pyramid level, concatenated.

    Pooling all levels (not only the top) keeps the fine, high-resolution features (where the
    pen tip and the thin ink lines are) that a plain ResNet's last stage has averaged away.
    """
    return jnp.concatenate([global_avg_pool(p) for p in fpn_levels(params, x_BxHxWxC)], axis=-1)


def init_resnet_encoder(
    key: jax.Array, in_ch: int, channels: tuple[int, ...], blocks_per_stage: int = 1
) -> Params:
    """The plain ResNet encoder of the ablation: same stages, no pyramid."""
    return {"resnet": init_resnet_stages(key, in_ch, channels, blocks_per_stage)}


def resnet_encoder(params: Params, x_BxHxWxC: jax.Array) -> jax.Array:
    """Image -> feat_BxC_last: global average pool of the last stage only."""
    return global_avg_pool(resnet_stages(params["resnet"], x_BxHxWxC)[-1])


# --------------------------------------------------------------------------------------------
# Recurrent layers.


def init_lstm_cell(key: jax.Array, in_dim: int, hidden: int) -> Params:
    """LSTM cell parameters, gates packed in the order (i, f, g, o) along the last axis.

    `w_x` (D x 4H) Glorot normal (std sqrt(2 / (D + 4H))), `w_h` (H x 4H) orthogonal per gate
    (keeps the recurrent map norm-preserving at init), `b` (4H,) zero except the forget-gate
    block, which is 1 so the cell starts by remembering (Jozefowicz et al., 2015).
    """
    kx, kh = jax.random.split(key)
    w_x = math.sqrt(2.0 / (in_dim + 4 * hidden)) * normal(kx, (in_dim, 4 * hidden))
    w_h = jnp.concatenate([orthogonal(k, hidden) for k in jax.random.split(kh, 4)], axis=1)
    b = jnp.zeros((4 * hidden,), jnp.float32).at[hidden : 2 * hidden].set(1.0)
    return {"w_x": w_x, "w_h": w_h, "b": b}


def lstm_cell(
    params: Params, carry: tuple[jax.Array, jax.Array], x_BxD: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One LSTM step (Hochreiter & Schmidhuber, 1997, with forget gate, no peepholes).

        [a_i, a_f, a_g, a_o] = x W_x + h W_h + b
        i = sigmoid(a_i), f = sigmoid(a_f), g = tanh(a_g), o = sigmoid(a_o)
        c' = f * c + i * g
        h' = o * tanh(c')

    Args:
      params: from `init_lstm_cell`.
      carry: (h_BxH, c_BxH), the previous hidden and cell state.
      x_BxD: the input at this step.

    Returns:
      (h'_BxH, c'_BxH).
    """
    h, c = carry
    a = x_BxD @ params["w_x"] + h @ params["w_h"] + params["b"]
    a_i, a_f, a_g, a_o = jnp.split(a, 4, axis=-1)
    c = jax.nn.sigmoid(a_f) * c + jax.nn.sigmoid(a_i) * jnp.tanh(a_g)
    h = jax.nn.sigmoid(a_o) * jnp.tanh(c)
    return h, c


def lstm(
    params: Params,
    x_TxBxD: jax.Array,
    h0_BxH: jax.Array,
    c0_BxH: jax.Array,
    reverse: bool = False,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """A unidirectional LSTM over time with `jax.lax.scan`.

    Args:
      params: from `init_lstm_cell`.
      x_TxBxD: inputs, time-major.
      h0_BxH, c0_BxH: initial states.
      reverse: run from t = T-1 down to 0; the outputs stay at their own time index, so
        h_TxBxH[t] has seen x[t:], not x[:t+1].

    Returns:
      (h_TxBxH, (h_final_BxH, c_final_BxH)): the hidden state at every step and the final state.
    """

    def step(carry, x_BxD):
        carry = lstm_cell(params, carry, x_BxD)
        return carry, carry[0]

    (h, c), h_TxBxH = jax.lax.scan(step, (h0_BxH, c0_BxH), x_TxBxD, reverse=reverse)
    return h_TxBxH, (h, c)


def init_bilstm(key: jax.Array, in_dim: int, hidden: int) -> Params:
    """Two independent LSTM cells: `{"fwd": ..., "bwd": ...}`."""
    k_fwd, k_bwd = jax.random.split(key)
    return {
        "fwd": init_lstm_cell(k_fwd, in_dim, hidden),
        "bwd": init_lstm_cell(k_bwd, in_dim, hidden),
    }


def bilstm(params: Params, x_TxBxD: jax.Array) -> jax.Array:
    """Bidirectional LSTM (zero initial states): forward scan and `reverse=True` scan.

    Returns:
      h_TxBx2H: [forward h_t (seen x[:t+1]), backward h_t (seen x[t:])] at every step t.
    """
    b = x_TxBxD.shape[1]
    hidden = params["fwd"]["w_h"].shape[0]
    zeros = jnp.zeros((b, hidden), x_TxBxD.dtype)
    h_fwd, _ = lstm(params["fwd"], x_TxBxD, zeros, zeros)
    h_bwd, _ = lstm(params["bwd"], x_TxBxD, zeros, zeros, reverse=True)
    return jnp.concatenate([h_fwd, h_bwd], axis=-1)
