"""The policy: a variational encoder, a (Bi)LSTM latent predictor and pose/image decoders.

The paper's planning policy pi(s_{t+1} | s_t) (Xie et al., "variational imitation learning"):

1. Encoder q(z|s), per window step t: the camera image through the residual feature-pyramid
   network (`nn.fpn_encoder`; `nn.resnet_encoder` for the ablation), concatenated with the
   pen pose, the time and the glyph embedding, through an MLP -> (mu_t, log sigma_t), a
   diagonal Gaussian. Training samples z_t = mu_t + sigma_t * eps (reparameterization);
   evaluation, and the non-variational ablation, use z_t = mu_t.
2. Latent prediction: a BiLSTM (an LSTM for the ablation) over the window's latents, each
   step's input [z_t, glyph embedding]; its output at the last step, through a dense layer, is
   the predicted next latent z_{T+1}.
3. Decoders p(s'|z) from z_{T+1}: the next pen pose (MLP -> translation, as a residual on the
   last pose's translation, and a unit quaternion) and the next camera
   image (transposed convolutions -> HxWx3 in [0, 1]). With `pose_skip` the pose MLP also sees
   the last pose itself, not only through the latent (see `ModelConfig`). With `pen_head` a
   third decoder, from the same input as the pose MLP, gives the logit of "the pen is pressed
   at the next step" (see `ModelConfig.pen_head`). With `glimpse` both also see a patch of
   the reference glyph sampled around where the pen is over it (`glimpse_samples`; an
   extension of the paper's model, see `ModelConfig.glimpse`).

The reference glyph (a rendered image of the target character, 1 = ink) is the character
conditioning. A small CNN embeds it once per sample; the embedding enters the encoder and,
again, every LSTM input step: through that bypass the character identity does not have to
pass the KL-regularized latent bottleneck, which would otherwise pay to keep it.

All inputs are normalized floats (normalization is the data side's job and is saved with the
weights): images in [0, 1], pose = (normalized tip translation (3), unit quaternion wxyz (4)),
glyph in [0, 1], time = seconds since the demonstration's start / 10.

The window, online (closed loop), step by step
-----------------------------------------------
The policy sees the last W = `cfg.window` observations, oldest first. At control step k:

1. Observe o_k = (image, pose, time) (+ the glyph, the same for the whole episode).
2. Slide it into the window: the window holds (o_{k-W+1}, ..., o_k). For k < W-1 the missing
   older slots are filled with the FIRST observation o_0, so at k = 0 the window is W copies of
   o_0. Training windows must be padded the same way (repeat the first frame of the
   demonstration), so that the start of an episode looks the same in training and online.
3. Run the policy on the window (evaluation mode: z = mu) -> the predicted next pose, with its
   quaternion canonicalized to w >= 0. The controller (IK) tracks it; repeat.

`policy_step(params, cfg, state, obs) -> (pose_7, pen_logit, state)` does exactly that for one rollout
(vmap it over seeds; all of it jits and scans). Because the encoder is per frame and
batch-independent (GroupNorm), the window state stores the encoder means mu_t of the last W
observations instead of the observations themselves: each step encodes one new frame, not W,
and gives the same result as `policy_apply(..., train=False)` on the same window of raw
observations (the tests check this).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.policy import nn
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Batch, Observation, WindowState

# --------------------------------------------------------------------------------------------
# Parameters.


@functools.partial(jax.jit, static_argnames="cfg")
def init_policy(key: jax.Array, cfg: ModelConfig) -> nn.Params:
    """All policy parameters as a nested dict (one key per leaf).

    Jitted: one compile per config instead of one per eager op and leaf shape (about 100 of
    them, each a separate XLA:CPU compile).
    """
    (k_img, k_glyph, k_head, k_lstm, k_latent, k_pose, k_image_dec, k_glimpse) = jax.random.split(
        key, 8
    )
    z = cfg.latent_dim
    if cfg.encoder == "fpn":
        image_encoder = nn.init_fpn_encoder(
            k_img, 3, cfg.channels, cfg.fpn_channels, cfg.blocks_per_stage
        )
    else:
        image_encoder = nn.init_resnet_encoder(k_img, 3, cfg.channels, cfg.blocks_per_stage)

    head_in = cfg.image_feature_dim + cfg.glyph_dim + 7 + int(cfg.use_time)
    head_out = 2 * z if cfg.variational else z
    lstm_in = z + cfg.glyph_dim
    if cfg.bidirectional:
        lstm = nn.init_bilstm(k_lstm, lstm_in, cfg.lstm_hidden)
    else:
        lstm = nn.init_lstm_cell(k_lstm, lstm_in, cfg.lstm_hidden)
    lstm_out = cfg.lstm_hidden * (2 if cfg.bidirectional else 1)

    # The pose head starts near "no motion, pen straight down": tiny last-layer weights, and the
    # quaternion bias at the identity (the pen-down orientation, see common conventions), so
    # the unit normalization never starts near the zero vector, where its gradient blows up.
    pose_in = (
        z + (7 + cfg.glyph_dim if cfg.pose_skip else 0) + cfg.glimpse * cfg.glimpse_dim
        + 3 * cfg.aim
    )  # fmt: skip
    k_pose, k_pen = jax.random.split(k_pose)
    pose_decoder = nn.init_mlp(k_pose, (pose_in, cfg.decoder_hidden, cfg.decoder_hidden, 7), 0.01)
    last = f"dense_{len(pose_decoder) - 1}"
    pose_decoder[last]["b"] = jnp.array([0, 0, 0, 1, 0, 0, 0], jnp.float32)

    return (
        {
            "image_encoder": image_encoder,
            "glyph_encoder": _init_glyph_encoder(k_glyph, cfg),
            "encoder_head": nn.init_mlp(k_head, (head_in, cfg.encoder_hidden, head_out), 0.1),
            "lstm": lstm,
            "latent_head": nn.init_dense(k_latent, lstm_out, z),
            "pose_decoder": pose_decoder,
            "image_decoder": _init_image_decoder(k_image_dec, cfg),
        }
        | (
            {"pen_decoder": nn.init_mlp(k_pen, (pose_in, cfg.decoder_hidden, 1), 0.01)}
            if cfg.pen_head
            else {}
        )
        | (
            {
                "glimpse_encoder": nn.init_mlp(
                    k_glimpse, (cfg.glimpse_size**2, cfg.decoder_hidden, cfg.glimpse_dim)
                )
            }
            if cfg.glimpse
            else {}
        )
    )


def _init_glyph_encoder(key: jax.Array, cfg: ModelConfig) -> nn.Params:
    keys = jax.random.split(key, len(cfg.glyph_channels) + 1)
    params = {}
    prev = 1
    for i, ch in enumerate(cfg.glyph_channels):
        params[f"conv_{i}"] = nn.init_conv2d(keys[i], prev, ch, 3)
        params[f"norm_{i}"] = nn.init_group_norm(ch)
        prev = ch
    params["out"] = nn.init_dense(keys[-1], prev, cfg.glyph_dim)
    return params


def _init_image_decoder(key: jax.Array, cfg: ModelConfig) -> nn.Params:
    n = len(cfg.channels)
    h0 = cfg.image_size // 2**n
    # Mirror of the encoder: channels[-1] at stride 2^n, up to 3 (RGB) at full resolution.
    widths = [*reversed(cfg.channels), 3]
    keys = jax.random.split(key, n + 1)
    params = {"dense": nn.init_dense(keys[0], cfg.latent_dim, h0 * h0 * widths[0])}
    for i in range(n):
        params[f"up_{i}"] = nn.init_conv_transpose2d(keys[i + 1], widths[i], widths[i + 1], 4)
        if i < n - 1:
            params[f"norm_{i}"] = nn.init_group_norm(widths[i + 1])
    return params


# --------------------------------------------------------------------------------------------
# The network, piece by piece.


def embed_glyph(params: nn.Params, cfg: ModelConfig, glyph_BxGxG: jax.Array) -> jax.Array:
    """Reference glyph -> embedding_BxE (E = cfg.glyph_dim)."""
    del cfg  # The structure is in the params.
    p = params["glyph_encoder"]
    x = (2.0 * glyph_BxGxG - 1.0)[..., None]
    for i in range(len(p) // 2):
        x = jax.nn.relu(nn.group_norm(p[f"norm_{i}"], nn.conv2d(p[f"conv_{i}"], x, 2)))
    return nn.dense(p["out"], nn.global_avg_pool(x))


def glimpse_samples(cfg: ModelConfig, glyph_BxGxG: jax.Array, uv_Bx2: jax.Array) -> jax.Array:
    """The glyph around the pen: glimpse_BxKxK bilinear samples (K = cfg.glimpse_size).

    Sample (i, j) is at glyph pixel (row, column) = (v G - 1/2, u G - 1/2) + ((i, j) -
    (K - 1) / 2) * glimpse_stride; 0 (no ink) off the glyph. Row i grows towards the
    character's bottom, column j towards its right, as in the glyph image.
    """
    g = glyph_BxGxG.shape[-1]
    offsets_K = (jnp.arange(cfg.glimpse_size, dtype=jnp.float32) - (cfg.glimpse_size - 1) / 2) * (
        cfg.glimpse_stride
    )

    def one(glyph_GxG, uv_2):
        rows_KxK, cols_KxK = jnp.meshgrid(
            uv_2[1] * g - 0.5 + offsets_K, uv_2[0] * g - 0.5 + offsets_K, indexing="ij"
        )
        return jax.scipy.ndimage.map_coordinates(
            glyph_GxG, [rows_KxK, cols_KxK], order=1, mode="constant", cval=0.0
        )

    return jax.vmap(one)(glyph_BxGxG, uv_Bx2)


def _condition(
    params: nn.Params,
    cfg: ModelConfig,
    glyph_BxE: jax.Array,
    glyph_BxGxG: jax.Array,
    pen_uv_Bx2: jax.Array | None,
    glimpse_BxGxG: jax.Array | None = None,
    aim_Bx3: jax.Array | None = None,
) -> jax.Array:
    """The decoders' conditioning: the glyph embedding, with `cfg.glimpse` the glimpse's
    feature (of glimpse_BxGxG with `cfg.glimpse_ahead`), with `cfg.aim` the aim."""
    parts = [glyph_BxE]
    if cfg.glimpse:
        if pen_uv_Bx2 is None:
            raise ConfigError("a ModelConfig.glimpse model needs the pen's glyph position (pen_uv)")
        if cfg.glimpse_ahead > 0:
            if glimpse_BxGxG is None:
                raise ConfigError("this ModelConfig's glimpse needs its own image (glimpse_BxGxG)")
            glyph_BxGxG = glimpse_BxGxG
        patch_BxKxK = glimpse_samples(cfg, glyph_BxGxG, pen_uv_Bx2)
        parts.append(
            nn.mlp(
                params["glimpse_encoder"],
                2.0 * patch_BxKxK.reshape(patch_BxKxK.shape[0], -1) - 1.0,
            )
        )
    if cfg.aim:
        if aim_Bx3 is None:
            raise ConfigError("a ModelConfig.aim model needs the aim (aim_Bx3, strokes.aim)")
        parts.append(aim_Bx3)
    return jnp.concatenate(parts, axis=-1) if len(parts) > 1 else glyph_BxE


def _encode_with_glyph(
    params: nn.Params,
    cfg: ModelConfig,
    image_BxTxHxWx3: jax.Array,
    pose_BxTx7: jax.Array,
    time_BxT: jax.Array,
    glyph_BxE: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    b, t = image_BxTxHxWx3.shape[:2]
    with jax.named_scope("image_encoder"):
        frames = 2.0 * image_BxTxHxWx3.reshape(b * t, *image_BxTxHxWx3.shape[2:]) - 1.0
        encode_image = nn.fpn_encoder if cfg.encoder == "fpn" else nn.resnet_encoder
        feat_BxTxF = encode_image(params["image_encoder"], frames).reshape(b, t, -1)
    parts = [
        feat_BxTxF,
        jnp.broadcast_to(glyph_BxE[:, None], (b, t, glyph_BxE.shape[-1])),
        pose_BxTx7,
    ]
    if cfg.use_time:
        parts.append(time_BxT[..., None])
    with jax.named_scope("encoder_head"):
        out = nn.mlp(params["encoder_head"], jnp.concatenate(parts, axis=-1))
    if cfg.variational:
        mu, logstd = jnp.split(out, 2, axis=-1)
    else:
        mu, logstd = out, jnp.zeros_like(out)
    return mu, logstd


def encode(
    params: nn.Params,
    cfg: ModelConfig,
    image_BxTxHxWx3: jax.Array,
    pose_BxTx7: jax.Array,
    glyph_BxGxG: jax.Array,
    time_BxT: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """The encoder q(z|s) at every window step (the image, the pose and the time).

    Returns:
      (mu_BxTxZ, logstd_BxTxZ): mean and log standard deviation of the diagonal Gaussian
      (logstd is zeros, and unused, when not `cfg.variational`).
    """
    glyph_BxE = embed_glyph(params, cfg, glyph_BxGxG)
    return _encode_with_glyph(params, cfg, image_BxTxHxWx3, pose_BxTx7, time_BxT, glyph_BxE)


def predict_latent(
    params: nn.Params, cfg: ModelConfig, z_BxTxZ: jax.Array, glyph_BxE: jax.Array
) -> jax.Array:
    """(Bi)LSTM over the window's latents -> the predicted next latent z_next_BxZ."""
    b, t, _ = z_BxTxZ.shape
    glyph_BxTxE = jnp.broadcast_to(glyph_BxE[:, None], (b, t, glyph_BxE.shape[-1]))
    x_TxBxD = jnp.swapaxes(jnp.concatenate([z_BxTxZ, glyph_BxTxE], axis=-1), 0, 1)
    if cfg.bidirectional:
        h_TxBxH = nn.bilstm(params["lstm"], x_TxBxD)
    else:
        zeros = jnp.zeros((b, cfg.lstm_hidden), x_TxBxD.dtype)
        h_TxBxH, _ = nn.lstm(params["lstm"], x_TxBxD, zeros, zeros)
    return nn.dense(params["latent_head"], h_TxBxH[-1])


def _decoder_input(cfg: ModelConfig, z_BxZ, last_pose_Bx7, glyph_BxE) -> jax.Array:
    if cfg.pose_skip:
        return jnp.concatenate([z_BxZ, last_pose_Bx7, glyph_BxE], axis=-1)
    return z_BxZ


def decode_pose(
    params: nn.Params,
    cfg: ModelConfig,
    z_BxZ: jax.Array,
    last_pose_Bx7: jax.Array,
    glyph_BxE: jax.Array,
) -> jax.Array:
    """Next pose_Bx7: translation (a residual on last_pose's, `cfg.residual_scale`) + unit quat.

    `glyph_BxE` (the decoders' conditioning, `_condition`: the glyph embedding, and the
    glimpse feature with `cfg.glimpse`) is used with `cfg.pose_skip`.

    The quaternion is NOT sign-canonicalized here: the loss is sign-invariant, and flipping at
    w = 0 would make the output discontinuous. `canonicalize_pose` does it at output time.
    """
    out = nn.mlp(params["pose_decoder"], _decoder_input(cfg, z_BxZ, last_pose_Bx7, glyph_BxE))
    trans = cfg.residual_scale * out[..., :3] + last_pose_Bx7[..., :3]
    quat = out[..., 3:]
    quat = quat * jax.lax.rsqrt(jnp.sum(quat * quat, axis=-1, keepdims=True) + 1e-12)
    return jnp.concatenate([trans, quat], axis=-1)


def decode_pen(
    params: nn.Params,
    cfg: ModelConfig,
    z_BxZ: jax.Array,
    last_pose_Bx7: jax.Array,
    glyph_BxE: jax.Array,
) -> jax.Array:
    """Logit_B of "the pen is pressed at the next step" (`cfg.pen_head` models only).

    The head sees the pen's height. (Tried without it, against its copying "pressed now":
    it then never fired in closed loop, since away from the height the press is ambiguous
    for the ~10 steps of the descent. The planner lets the height decoder lift instead,
    see `calligrax.policy.planner`.)
    """
    x = _decoder_input(cfg, z_BxZ, last_pose_Bx7, glyph_BxE)
    return nn.mlp(params["pen_decoder"], x)[..., 0]


def decode_image(params: nn.Params, cfg: ModelConfig, z_BxZ: jax.Array) -> jax.Array:
    """Next image_BxHxWx3 in [0, 1] from the latent (dense -> transposed convs -> sigmoid)."""
    p = params["image_decoder"]
    n = len(cfg.channels)
    h0 = cfg.image_size // 2**n
    x = jax.nn.relu(nn.dense(p["dense"], z_BxZ)).reshape(z_BxZ.shape[0], h0, h0, -1)
    for i in range(n - 1):
        x = jax.nn.relu(nn.group_norm(p[f"norm_{i}"], nn.conv_transpose2d(p[f"up_{i}"], x, 2)))
    # The last upsampling writes RGB directly: a conv after it at full resolution would be
    # the decoder's most expensive layer.
    return jax.nn.sigmoid(nn.conv_transpose2d(p[f"up_{n - 1}"], x, 2))


def _check_batch(cfg: ModelConfig, batch: Batch) -> None:
    b = batch.image_BxTxHxWx3.shape[0]
    want = {
        "image_BxTxHxWx3": (b, cfg.window, cfg.image_size, cfg.image_size, 3),
        "pose_BxTx7": (b, cfg.window, 7),
        "glyph_BxGxG": (b, cfg.glyph_size, cfg.glyph_size),
        "time_BxT": (b, cfg.window),
    }
    for name, shape in want.items():
        got = getattr(batch, name).shape
        if got != shape:
            raise ConfigError(f"Batch.{name} has shape {got}; the ModelConfig needs {shape}")


def policy_apply(
    params: nn.Params, cfg: ModelConfig, batch: Batch, key: jax.Array | None, train: bool
) -> dict[str, jax.Array]:
    """The policy on a batch of windows.

    Args:
      params: from `init_policy(key, cfg)`.
      cfg: the model config.
      batch: the inputs (targets, if present, are ignored).
      key: PRNG key for the reparameterized sample; only used (and required) when
        `train` and `cfg.variational`.
      train: sample z (True) or use the mean (False, evaluation).

    Returns:
      dict with next_pose_Bx7 (quaternion unit, not sign-canonicalized), next_image_BxHxWx3 in
      [0, 1], mu_BxTxZ, logstd_BxTxZ, and with `cfg.pen_head` pen_logit_B.
    """
    _check_batch(cfg, batch)
    glyph_BxE = embed_glyph(params, cfg, batch.glyph_BxGxG)
    mu, logstd = _encode_with_glyph(
        params, cfg, batch.image_BxTxHxWx3, batch.pose_BxTx7, batch.time_BxT, glyph_BxE
    )
    if train and cfg.variational:
        if key is None:
            raise ConfigError("policy_apply(train=True) of a variational model needs a PRNG key")
        z = mu + jnp.exp(logstd) * nn.normal(key, mu.shape, mu.dtype)
    else:
        z = mu
    with jax.named_scope("latent_prediction"):
        z_next = predict_latent(params, cfg, z, glyph_BxE)
    with jax.named_scope("decoders"):
        last_pose = batch.pose_BxTx7[:, -1]
        cond_BxE = _condition(
            params,
            cfg,
            glyph_BxE,
            batch.glyph_BxGxG,
            batch.pen_uv_Bx2,
            batch.glimpse_BxGxG,
            batch.aim_Bx3,
        )
        next_pose = decode_pose(params, cfg, z_next, last_pose, cond_BxE)
        next_image = decode_image(params, cfg, z_next)
        out = {
            "next_pose_Bx7": next_pose,
            "next_image_BxHxWx3": next_image,
            "mu_BxTxZ": mu,
            "logstd_BxTxZ": logstd,
        }
        if cfg.pen_head:
            out["pen_logit_B"] = decode_pen(params, cfg, z_next, last_pose, cond_BxE)
    return out


# --------------------------------------------------------------------------------------------
# Online use.


def init_window_state(cfg: ModelConfig) -> WindowState:
    """An empty window for one rollout (the first `policy_step` fills it)."""
    return WindowState(
        mu_WxZ=jnp.zeros((cfg.window, cfg.latent_dim), jnp.float32),
        count=jnp.zeros((), jnp.int32),
    )


def policy_step(
    params: nn.Params, cfg: ModelConfig, state: WindowState, obs: Observation
) -> tuple[jax.Array, jax.Array, WindowState]:
    """One closed-loop control step of one rollout (see the module docstring).

    Args:
      params, cfg: the policy.
      state: the window so far (`init_window_state(cfg)` at the episode's start).
      obs: this step's observation.

    Returns:
      (pose_7, pen_logit, state): the predicted next pose (normalized translation, unit
      quaternion with w >= 0), the pen-down logit (NaN without `cfg.pen_head`) and the window
      including `obs`.
    """
    glyph_1xE = embed_glyph(params, cfg, obs.glyph_GxG[None])
    mu, _ = _encode_with_glyph(
        params,
        cfg,
        obs.image_HxWx3[None, None],
        obs.pose_7[None, None],
        jnp.reshape(obs.time, (1, 1)),
        glyph_1xE,
    )
    mu_Z = mu[0, 0]
    slid = jnp.concatenate([state.mu_WxZ[1:], mu_Z[None]], axis=0)
    # The first observation fills every slot: the window's start is padded by repeating it.
    mu_WxZ = jnp.where(state.count == 0, jnp.broadcast_to(mu_Z, slid.shape), slid)
    z_next = predict_latent(params, cfg, mu_WxZ[None], glyph_1xE)
    uv = None if obs.pen_uv_2 is None else obs.pen_uv_2[None]
    glimpse = None if obs.glimpse_GxG is None else obs.glimpse_GxG[None]
    aim = None if obs.aim_3 is None else obs.aim_3[None]
    cond_1xE = _condition(params, cfg, glyph_1xE, obs.glyph_GxG[None], uv, glimpse, aim)
    pose_7 = geometry.canonicalize_pose(
        decode_pose(params, cfg, z_next, obs.pose_7[None], cond_1xE)[0]
    )
    if cfg.pen_head:
        pen_logit = decode_pen(params, cfg, z_next, obs.pose_7[None], cond_1xE)[0]
    else:
        pen_logit = jnp.full((), jnp.nan, pose_7.dtype)
    return pose_7, pen_logit, dataclasses.replace(state, mu_WxZ=mu_WxZ, count=state.count + 1)
