"""Typed errors. Every user mistake raises a subclass of `CalligraxError`.

The message names the offending value, file or field and says what would be valid;
CLIs catch `CalligraxError`, print its one-line message and exit non-zero.
"""

from __future__ import annotations


class CalligraxError(Exception):
    """Base of every error calligrax raises for bad input."""


class UnknownCharacterError(CalligraxError):
    """A character that KanjiVG does not cover."""


class GlyphParseError(CalligraxError):
    """Malformed KanjiVG SVG or path data."""


class RecordingError(CalligraxError):
    """A missing, truncated or malformed MCAP recording."""


class CheckpointError(CalligraxError):
    """A missing checkpoint, or one that does not match the config or data."""


class ConfigError(CalligraxError):
    """A bad config field, override or CLI flag."""
