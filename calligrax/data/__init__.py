"""Demonstrations: MCAP recordings with Foxglove schemas, their generation and checks."""
