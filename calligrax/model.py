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
   last pose's translation when `residual_pose`, and a unit quaternion) and the next camera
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
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from calligrax import nn
from calligrax.errors import ConfigError

ENCODERS = ("fpn", "resnet")
STROKE_TIME_MODES = ("turn", "phase")
"""`ModelConfig.stroke_time`'s values (what they count: `calligrax.strokes.TIME_MODES`)."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the policy. The defaults are the small CPU model, `full()` the GPU one.

    The CPU defaults are narrow because the cost is at the stride-2 level: B x W frames (256 at
    batch 32) of 32 x 32 feature maps. One jitted value_and_grad of the loss at batch 32 on the
    2-core development CPU (measured): 0.26 s idle (0.44 s of CPU time over both cores), 0.45 to
    0.6 s while other jobs share the cores; channels (8, 16, 32, 64) with fpn_channels 16 take
    about 1 s. Nearly all of it is the per-frame image encoder (window 1: 0.08 s).

    Attributes:
      image_size: camera image height = width [px]; divisible by 2^len(channels).
      channels: ResNet stage widths; stage i outputs at stride 2^(i+1).
      blocks_per_stage: residual blocks per stage.
      fpn_channels: width of every pyramid level (the encoder feature is len(channels) * this).
      glyph_size: reference glyph height = width [px]; divisible by 2^len(glyph_channels).
      glyph_channels: widths of the glyph CNN's stride-2 convs.
      glyph_dim: glyph embedding size.
      encoder_hidden: hidden width of the encoder head MLP.
      latent_dim: Z, the size of the latent z.
      lstm_hidden: hidden size of each LSTM direction.
      decoder_hidden: hidden width of the pose decoder MLP.
      window: W, the number of past observations the policy sees.
      encoder: "fpn" (the paper) or "resnet" (ablation: only the last stage pooled).
      bidirectional: BiLSTM (the paper) or a forward LSTM (ablation).
      variational: q(z|s) a Gaussian with reparameterized samples (the paper) or z = mu.
      use_time: feed the time input to the encoder.
      residual_pose: predict the next translation as a residual on the last pose's.
      residual_scale: the residual is this times the decoder's output (normalized units).
        One control step moves the pen a few mm, 0.1 normalized units with the isotropic
        ~25 mm scale of `calligrax.normalize`; scaling lets the decoder output O(1) numbers
        instead of learning a tiny one against an unscaled regression target.
      pose_skip: the pose (and pen) decoder's input is [z_{T+1}, last pose, glyph embedding]
        instead of z_{T+1} alone.
        Why: through the KL-regularized latent the position is known only to a few mm, so a
        policy trained with shifted input poses cannot tell the shift and learns to ignore
        it (measured: a shift of d mm comes out as d mm, feedback gain 0); it then never
        steers back when the closed loop drifts. The exact last pose lets the decoder
        compare where the pen is with where the path goes; the glyph embedding tells it which
        path (measured: without it a five-character model wrote the same stroke, 人's first,
        for every character). (Not the last step's motion as
        well: tried, the policy then copies its own velocity, stops at the hover point above
        a stroke and never presses; the "copycat" failure of Wen et al., 2020.)
      pen_head: also predict whether the pen is pressed at the next step (a logit, trained
        with binary cross-entropy on the expert's pen-down flags). Why: pressing is a
        discrete event at an uncertain time (the styles' speeds differ), and a regression
        of the height averages over it: measured, a policy that tracked the in-plane path
        to within a millimetre hovered 3 to 5 mm above the paper and never wrote; the same
        policy with the press depth forced where the expert presses wrote its character
        completely. The planner (`calligrax.policy`) presses to the demonstrations' press
        height where the head says so.
      glimpse: the pose and pen decoders also see a glimpse of the reference glyph around the
        pen: glimpse_size x glimpse_size bilinear samples of the glyph image, glimpse_stride
        glyph pixels apart, centred where the tip is over the glyph (`Batch.pen_uv_Bx2`),
        through an MLP to glimpse_dim features. Why: the glyph embedding is global (it
        tells which character, not where its strokes are to a millimetre), and completion
        needs the ink within about 1.5 mm of the centreline. Measured on a five-character
        model without it: 一 was written parallel to its stroke, 8 mm off, with nothing that
        pulled it back. The glimpse shows the decoder the stroke beside the pen directly, in
        the pen's own frame (a local, character-independent cue); with the pose drift
        augmentation it learns to steer onto it. Not the paper's (an extension; False is
        the paper's model).
      glimpse_size, glimpse_stride, glimpse_dim: the glimpse's samples per side, their
        spacing in glyph pixels (1.56 mm for the 64 px glyph of the 0.1 m box) and its
        feature size.
      stroke_guide: the conditioning image (`Batch.glyph_BxGxG`, and so the glyph embedding
        and the glimpse) is the one stroke being written or approached, shaded from its
        start, and the time input counts from when that stroke's turn began; which stroke it
        is, the planner counts from its own presses (`calligrax.strokes`). Why: conditioned
        on the whole character, a five-character policy wrote the first stroke and then lost
        the stroke order. Needs `pen_head` (the count is of presses). Not the paper's (an
        extension; False is the paper's whole-character conditioning).
      stroke_time: what a stroke-guided policy's time input counts: "turn" (since the
        stroke's turn began) or "phase" (since the pen was last pressed or lifted); see
        `strokes.TIME_MODES`. "phase" measured no better (one training seed, `--seeds 1`).
      stroke_start: the pose and pen decoders also see the offset from the pen to the start
        of the guide's stroke over the glyph (`Batch.to_start_Bx2`,
        `normalize.offset_to_uv`). Why: with the stroke guide alone a five-character policy
        kept the order but went to the wrong place to begin some strokes (あ's third: it
        began in the middle of the loop). The guide image tells the start only through a
        global embedding of 21 training images; the offset is a local, character-independent
        cue. Measured (one training seed, `eval --seeds 1`): no better than without (the
        perturbed 一 wrote nothing), so it is off in `TrainConfig`'s default; a switch to
        study. Needs `stroke_guide`; not the paper's.
      time_skip: the pose and pen decoders also see the last frame's time input directly, not
        only through the encoder's latent. Why: probed at the state where the make-train
        policy stood still on あ's third stroke (`experiments/probe_decoder.py`), its
        prediction did not change when the time input went from 0 to 60 steps into the turn,
        nor with a fresh window or another camera frame: the decoder had learned a field over
        the pen's position and the guide alone, and where a stroke comes back near itself
        (あ's loop) the two directions of the field cancel; the time of the turn could tell
        the two passes apart. Measured (one training run, `eval --seeds 1`): no better, the
        same strokes fail (あ's third, 永's third, 書's second), so it is off in the default;
        a switch to study. Not the paper's.
      glimpse_ahead: > 0: the glimpse shows only the next glimpse_ahead KanjiVG units of the
        stroke from where the pen has got to along it (`strokes.advance_progress`, the
        pen's own pressed tips projected onto the stroke, never going back, at most
        `strokes.PROGRESS_STEP` a step), `strokes.ahead_window`; at the stroke's start that
        is its head. 0: off. Why: the decoder predicts from the pen's position and the
        glimpse (`experiments/probe_decoder.py`), and where a stroke comes back near itself
        (あ's third crosses itself 6 mm after its start), at a sharp turn, or on the way to
        a start over the stroke's own middle, one position and glimpse had two expert moves
        (measured: the pen stood still, took the later branch, or pressed mid-stroke). The
        window shows one branch, the next one. (Two earlier forms were measured and removed:
        the stroke's head alone until the pen had left its start, and the guide with the ink
        of the pen's own earlier tips taken away; the second made the closed loop zig-zag.)
        Needs `glimpse` and `stroke_guide`; not the paper's.
    """

    image_size: int = 64
    channels: tuple[int, ...] = (4, 8, 16, 32)
    blocks_per_stage: int = 1
    fpn_channels: int = 8
    glyph_size: int = 64
    glyph_channels: tuple[int, ...] = (8, 16, 32)
    glyph_dim: int = 32
    encoder_hidden: int = 128
    latent_dim: int = 64
    lstm_hidden: int = 128
    decoder_hidden: int = 128
    window: int = 8
    encoder: str = "fpn"
    bidirectional: bool = True
    variational: bool = True
    use_time: bool = True
    residual_pose: bool = True
    residual_scale: float = 0.1
    pose_skip: bool = True
    pen_head: bool = True
    glimpse: bool = False
    glimpse_size: int = 16
    glimpse_stride: float = 1.0
    glimpse_dim: int = 64
    stroke_guide: bool = False
    stroke_time: str = "turn"
    stroke_start: bool = False
    time_skip: bool = False
    glimpse_ahead: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(self, "glyph_channels", tuple(int(c) for c in self.glyph_channels))
        if self.encoder not in ENCODERS:
            raise ConfigError(f"ModelConfig.encoder={self.encoder!r}: must be one of {ENCODERS}")
        for name in (
            "image_size",
            "blocks_per_stage",
            "fpn_channels",
            "glyph_size",
            "glyph_dim",
            "encoder_hidden",
            "latent_dim",
            "lstm_hidden",
            "decoder_hidden",
            "window",
            "glimpse_size",
            "glimpse_dim",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"ModelConfig.{name}={getattr(self, name)}: must be >= 1")
        if not self.glimpse_stride > 0:
            raise ConfigError(f"ModelConfig.glimpse_stride={self.glimpse_stride}: must be > 0")
        if self.stroke_time not in STROKE_TIME_MODES:
            raise ConfigError(
                f"ModelConfig.stroke_time={self.stroke_time!r}: must be one of "
                + ", ".join(STROKE_TIME_MODES)
            )
        if self.stroke_start and not (self.stroke_guide and self.pose_skip):
            raise ConfigError("ModelConfig.stroke_start needs stroke_guide and pose_skip")
        if self.stroke_guide and not self.pen_head:
            raise ConfigError(
                "ModelConfig.stroke_guide counts the pen head's presses: set pen_head"
            )
        if self.glimpse and not self.pose_skip:
            raise ConfigError("ModelConfig.glimpse feeds the pose decoder's skip: set pose_skip")
        if self.glimpse_ahead and not (self.glimpse and self.stroke_guide):
            raise ConfigError("ModelConfig.glimpse_ahead needs glimpse and stroke_guide")
        if not self.glimpse_ahead >= 0:
            raise ConfigError(f"ModelConfig.glimpse_ahead={self.glimpse_ahead}: must be >= 0")
        for name in ("channels", "glyph_channels"):
            value = getattr(self, name)
            if not value or min(value) < 1:
                raise ConfigError(f"ModelConfig.{name}={value}: must be a non-empty tuple of >= 1")
        for size, stages, what in (
            (self.image_size, self.channels, "image_size/channels"),
            (self.glyph_size, self.glyph_channels, "glyph_size/glyph_channels"),
        ):
            if size % 2 ** len(stages):
                raise ConfigError(
                    f"ModelConfig.{what}: size {size} is not divisible by 2^{len(stages)}; "
                    f"use a multiple of {2 ** len(stages)} or fewer stages"
                )

    @classmethod
    def full(cls, **overrides) -> ModelConfig:
        """The GPU preset: wider stages, two blocks per stage, bigger latent and LSTM."""
        preset = dict(
            channels=(32, 64, 128, 256),
            blocks_per_stage=2,
            fpn_channels=64,
            glyph_channels=(16, 32, 64),
            glyph_dim=64,
            encoder_hidden=256,
            latent_dim=128,
            lstm_hidden=256,
            decoder_hidden=256,
        )
        preset.update(overrides)
        return cls(**preset)

    @property
    def image_feature_dim(self) -> int:
        """Size of the image encoder's output feature."""
        if self.encoder == "fpn":
            return len(self.channels) * self.fpn_channels
        return self.channels[-1]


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
      to_start_Bx2: the offset from the last pose's tip to the start of the guide's stroke over
        the glyph (`normalize.offset_to_uv`); needed by `ModelConfig.stroke_start` models.
      glimpse_BxGxG: the image the glimpse samples where it is not glyph_BxGxG: the guide
        cut to the stroke's next part (`ModelConfig.glimpse_ahead`); those models need it.
      next_pose_Bx7: target, the pose at the next control step (same normalization).
      next_image_BxHxWx3: target, the next camera frame, float32 in [0, 1].
      next_pen_down_B: target, 1.0 where the pen is pressed at the next step, else 0.0.
    """

    image_BxTxHxWx3: jax.Array
    pose_BxTx7: jax.Array
    glyph_BxGxG: jax.Array
    time_BxT: jax.Array
    pen_uv_Bx2: jax.Array | None = None
    to_start_Bx2: jax.Array | None = None
    glimpse_BxGxG: jax.Array | None = None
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
      to_start_2: the offset to the stroke's start (`Batch.to_start_Bx2`); `stroke_start`
        models.
      glimpse_GxG: what the glimpse samples (`Batch.glimpse_BxGxG`); `glimpse_ahead` models.
    """

    image_HxWx3: jax.Array
    pose_7: jax.Array
    glyph_GxG: jax.Array
    time: jax.Array
    pen_uv_2: jax.Array | None = None
    to_start_2: jax.Array | None = None
    glimpse_GxG: jax.Array | None = None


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
        z
        + (7 + cfg.glyph_dim if cfg.pose_skip else 0)
        + cfg.glimpse * cfg.glimpse_dim
        + 2 * cfg.stroke_start
        + int(cfg.time_skip)
    )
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
    to_start_Bx2: jax.Array | None = None,
    time_B: jax.Array | None = None,
    glimpse_BxGxG: jax.Array | None = None,
) -> jax.Array:
    """The decoders' conditioning: the glyph embedding, with `cfg.glimpse` the glimpse's
    feature (of glimpse_BxGxG with `cfg.glimpse_ahead`), with `cfg.stroke_start` the offset to
    the stroke's start, with `cfg.time_skip` the last frame's time input."""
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
    if cfg.stroke_start:
        if to_start_Bx2 is None:
            raise ConfigError("a ModelConfig.stroke_start model needs the offset to_start")
        parts.append(to_start_Bx2)
    if cfg.time_skip:
        parts.append(jnp.reshape(time_B, (-1, 1)).astype(glyph_BxE.dtype))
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
    """The encoder q(z|s) at every window step.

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
    """Next pose_Bx7: translation (residual on last_pose's if `cfg.residual_pose`) + unit quat.

    `glyph_BxE` (the decoders' conditioning, `_condition`: the glyph embedding, and the
    glimpse feature with `cfg.glimpse`) is used with `cfg.pose_skip`.

    The quaternion is NOT sign-canonicalized here: the loss is sign-invariant, and flipping at
    w = 0 would make the output discontinuous. `canonicalize_pose` does it at output time.
    """
    out = nn.mlp(params["pose_decoder"], _decoder_input(cfg, z_BxZ, last_pose_Bx7, glyph_BxE))
    trans = out[..., :3]
    if cfg.residual_pose:
        trans = cfg.residual_scale * trans + last_pose_Bx7[..., :3]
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
    see `calligrax.policy`.)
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


def canonicalize_pose(pose_x7: jax.Array) -> jax.Array:
    """Flips the quaternion part (..., 3:7) to w >= 0 (q and -q are the same rotation)."""
    quat = pose_x7[..., 3:]
    quat = jnp.where(quat[..., :1] < 0, -quat, quat)
    return jnp.concatenate([pose_x7[..., :3], quat], axis=-1)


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
            batch.to_start_Bx2,
            batch.time_BxT[:, -1],
            batch.glimpse_BxGxG,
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
) -> tuple[jax.Array, WindowState]:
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
    to_start = None if obs.to_start_2 is None else obs.to_start_2[None]
    time_1 = jnp.reshape(obs.time, (1,))
    glimpse = None if obs.glimpse_GxG is None else obs.glimpse_GxG[None]
    cond_1xE = _condition(
        params, cfg, glyph_1xE, obs.glyph_GxG[None], uv, to_start, time_1, glimpse
    )
    pose_7 = canonicalize_pose(decode_pose(params, cfg, z_next, obs.pose_7[None], cond_1xE)[0])
    if cfg.pen_head:
        pen_logit = decode_pen(params, cfg, z_next, obs.pose_7[None], cond_1xE)[0]
    else:
        pen_logit = jnp.full((), jnp.nan, pose_7.dtype)
    return pose_7, pen_logit, dataclasses.replace(state, mu_WxZ=mu_WxZ, count=state.count + 1)
