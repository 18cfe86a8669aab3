"""The policy's architecture config (`ModelConfig`): the default is the model `make train` trains."""

from __future__ import annotations

from dataclasses import dataclass

from calligrax.errors import ConfigError

ENCODERS = ("fpn", "resnet")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the policy; the defaults are the model `make train` trains.

    The paper's own model is `calligrax/configs/paper.json`, the GPU size `full.json`.
    Why each extension is on: `docs/decisions.md` (anchors named below).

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
      window: W, the number of past observations the policy sees (#default-model).
      encoder: "fpn" (the paper) or "resnet" (ablation: only the last stage pooled).
      bidirectional: BiLSTM (the paper) or a forward LSTM (ablation).
      variational: q(z|s) a Gaussian with reparameterized samples (the paper) or z = mu.
      use_time: feed the time input to the encoder.
      residual_scale: the next translation is the last pose's plus this times the decoder's
        output (normalized units; #residual-pose).
      pose_skip: the pose and pen decoders also see the last pose and the glyph embedding,
        not only the latent (#pose-skip).
      pen_head: also predict the logit of "the pen is pressed at the next step" (#pen-head).
      glimpse: the pose and pen decoders also see glimpse_size^2 bilinear samples of the
        guide around the pen, glimpse_stride glyph pixels apart, through an MLP to
        glimpse_dim features (#glimpse).
      glimpse_size, glimpse_stride, glimpse_dim: the glimpse's samples per side, their
        spacing in glyph pixels and its feature size.
      stroke_guide: the conditioning is the one stroke being written, counted by the stroke
        clock from the pen's presses, and time counts from that stroke's turn; needs
        pen_head (#stroke-guide).
      glimpse_ahead: > 0: the glimpse shows only the stroke's next glimpse_ahead KanjiVG
        units from the pen's progress along it; 0: the whole guide; needs glimpse and
        stroke_guide (#glimpse-ahead).
      aim: the pose and pen decoders also see the offset from the tip to where the clock's
        stroke goes on (its start before it is begun; `strokes.aim`); needs glimpse_ahead
        (#aim).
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
    window: int = 4
    encoder: str = "fpn"
    bidirectional: bool = True
    variational: bool = True
    use_time: bool = True
    residual_scale: float = 0.1
    pose_skip: bool = True
    pen_head: bool = True
    glimpse: bool = True
    glimpse_size: int = 16
    glimpse_stride: float = 1.0
    glimpse_dim: int = 64
    stroke_guide: bool = True
    glimpse_ahead: float = 12.0
    aim: bool = False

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
        if self.stroke_guide and not self.pen_head:
            raise ConfigError(
                "ModelConfig.stroke_guide counts the pen head's presses: set pen_head"
            )
        if self.glimpse and not self.pose_skip:
            raise ConfigError("ModelConfig.glimpse feeds the pose decoder's skip: set pose_skip")
        if self.glimpse_ahead and not (self.glimpse and self.stroke_guide):
            raise ConfigError("ModelConfig.glimpse_ahead needs glimpse and stroke_guide")
        if self.aim and not self.glimpse_ahead:
            raise ConfigError("ModelConfig.aim follows the progress of glimpse_ahead: set it")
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

    @property
    def image_feature_dim(self) -> int:
        """Size of the image encoder's output feature."""
        if self.encoder == "fpn":
            return len(self.channels) * self.fpn_channels
        return self.channels[-1]
