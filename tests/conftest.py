"""Shared test fixtures."""

from __future__ import annotations

from calligrax import model

# The tiny policy of the model and loss tests: one config, so their jit compiles are shared.
TINY_MODEL = model.ModelConfig(
    image_size=16,
    channels=(4, 8),
    fpn_channels=4,
    glyph_size=8,
    glyph_channels=(4,),
    glyph_dim=4,
    encoder_hidden=16,
    latent_dim=4,
    lstm_hidden=8,
    decoder_hidden=16,
    window=3,
)
