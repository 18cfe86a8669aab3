"""Contact sheets of demonstration folders (`calligrax data sheet`).

A sheet draws one row per character: for its first few demonstrations (by file name), the last
camera frame (upscaled, nearest neighbour) beside the written canvas, under a label with the
file's codepoint and index (e.g. `06c38_000`). cv2's Hershey fonts have no CJK glyphs, so
labels are codepoints, not the characters themselves.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from calligrax import io
from calligrax.data.demo import Demo
from calligrax.data.folders import file_codepoint, list_demos
from calligrax.data.recordings import read_demo
from calligrax.errors import ConfigError, RecordingError
from calligrax.viz import figures

SHEET_PAD = 4  # [px] between tiles and around the sheet
SHEET_LABEL_H = 16  # [px] label strip above each tile
_BACKGROUND = 160  # mid grey, so white paper and dark frames both stand out
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def sheet_size(n_characters: int, per_character: int, cell: int) -> tuple[int, int]:
    """(height, width) [px] of a contact sheet.

    A tile is a label strip of SHEET_LABEL_H over [camera | canvas], each cell x cell; tiles are
    SHEET_PAD apart with SHEET_PAD around the sheet.
    """
    height = SHEET_PAD + n_characters * (SHEET_LABEL_H + cell + SHEET_PAD)
    width = SHEET_PAD + per_character * (2 * cell + SHEET_PAD)
    return height, width


def _fit(image: np.ndarray, cell: int) -> np.ndarray:
    """`image` (HxW or HxWx3 uint8) resized to cell x cell RGB: nearest when enlarging (crisp
    pixels), area averaging when shrinking (thin strokes do not vanish)."""
    grow = cell >= max(image.shape[:2])
    out = cv2.resize(
        image, (cell, cell), interpolation=cv2.INTER_NEAREST if grow else cv2.INTER_AREA
    )
    return np.repeat(out[..., None], 3, axis=2) if out.ndim == 2 else out


def render_sheet(
    rows: Sequence[Sequence[tuple[str, Demo]]], per_character: int, cell: int
) -> np.ndarray:
    """Draws a contact sheet.

    Args:
      rows: per character, up to `per_character` (label, demo) pairs.
      per_character: tiles per row.
      cell: side [px] of the camera frame and of the canvas in a tile.

    Returns:
      sheet_HxWx3: uint8 RGB, of size `sheet_size(len(rows), per_character, cell)`.
    """
    height, width = sheet_size(len(rows), per_character, cell)
    sheet = np.full((height, width, 3), _BACKGROUND, np.uint8)
    for i, row in enumerate(rows):
        top = SHEET_PAD + i * (SHEET_LABEL_H + cell + SHEET_PAD)
        for j, (label, demo) in enumerate(row[:per_character]):
            left = SHEET_PAD + j * (2 * cell + SHEET_PAD)
            y = top + SHEET_LABEL_H
            sheet[y : y + cell, left : left + cell] = _fit(demo.image_TxHxWx3[-1], cell)
            sheet[y : y + cell, left + cell : left + 2 * cell] = _fit(demo.canvas_HxW, cell)
            cv2.putText(
                sheet,
                label,
                (left + 2, top + SHEET_LABEL_H - 4),
                _FONT,
                0.4,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
    return sheet


def make_sheet(
    directory: str | os.PathLike, out: str | os.PathLike, per_character: int = 4, cell: int = 128
) -> tuple[int, int]:
    """Writes the contact sheet of `directory` to `out` (PNG).

    Only the first `per_character` files of each character are read. Files named by
    `demo_path` are grouped by the codepoint in their name; others are read to find theirs.

    Returns:
      (number of characters, number of demonstrations drawn).
    """
    out = io.check_output_file(out, "--out", ".png")
    if per_character < 1:
        raise ConfigError(f"--per-character {per_character}: expected >= 1")
    if not 8 <= cell <= 1024:
        raise ConfigError(f"--cell {cell}: expected 8 to 1024 px")
    groups: dict[str, list[tuple[str, Demo]]] = {}
    for path in list_demos(directory):
        codepoint = file_codepoint(path)
        key = chr(codepoint) if codepoint is not None else None
        if key is not None and len(groups.get(key, [])) >= per_character:
            continue
        demo = read_demo(path)
        if key is not None and key != demo.char:
            raise RecordingError(f"{path}: holds {demo.char!r} but its name says {codepoint:05x}")
        group = groups.setdefault(demo.char, [])
        if len(group) < per_character:
            group.append((path.stem, demo))
    rows = [groups[c] for c in sorted(groups)]
    figures.save_png(out, render_sheet(rows, per_character, cell))
    return len(rows), sum(len(r) for r in rows)
