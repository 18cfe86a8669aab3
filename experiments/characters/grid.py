"""A compact grid of an evaluation's characters: per character its reference, then the
canvases of the first nominal seeds, framed green where the writing completed.

    python experiments/characters/grid.py REPORT_DIR --out FIGURE.png [--seeds 3] [--cols 10]

REPORT_DIR is an `eval --out` folder (report.json and canvases/). Characters run left to
right, `--cols` per block; each block is a row of references over `--seeds` rows of
nominal canvases (seeds in the report's order).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.viz import figures

TILE_PX = 96
_EVAL = EvalConfig()
REFERENCE_UNITS = _EVAL.score.reference_width_mm / (1e3 * _EVAL.box.size) * glyphs.KANJIVG_SIZE
"""The reference's stroke width in KanjiVG units, as evaluation's own canvases draw it."""


def build(folder: Path, seeds: int, cols: int):
    """The grid as an RGB uint8 image."""
    report = json.loads((folder / "report.json").read_text())
    tiles, labels, frames = [], [], []
    chars = list(report["per_character"])
    for start in range(0, len(chars), cols):
        block = chars[start : start + cols]
        rows = [[] for _ in range(seeds + 1)]
        for char in block:
            entry = report["per_character"][char]
            ref = glyphs.render_reference(glyphs.load_glyph(char), 200, REFERENCE_UNITS)
            rows[0].append((figures.resize(ref, TILE_PX), f"U+{ord(char):04X}", None))
            for k, ep in enumerate(entry["nominal"]["episodes"][:seeds]):
                image = cv2.imread(str(folder / ep["canvas"]), cv2.IMREAD_GRAYSCALE)
                done = ep["completion"]
                colour = figures.OK_RGB if done else figures.FAIL_RGB
                rows[k + 1].append((figures.resize(image, TILE_PX), f"seed {ep['seed']}", colour))
        for row in rows:
            blank = np.full((TILE_PX, TILE_PX), 255, np.uint8)
            row += [(blank, "", None)] * (cols - len(row))
            for tile, label, frame in row:
                tiles.append(tile)
                labels.append(label)
                frames.append(frame)
    return figures.grid(tiles, cols=cols, labels=labels, frames=frames, pad=3, frame_px=2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path, help="an eval --out folder")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--seeds", type=int, default=3, help="nominal seeds per character")
    parser.add_argument("--cols", type=int, default=10, help="characters per block")
    args = parser.parse_args()
    if not (args.report / "report.json").is_file():
        raise SystemExit(
            f"error: {args.report}/report.json does not exist: give an eval --out folder"
        )
    figures.save_png(args.out, build(args.report, args.seeds, args.cols))
    print(args.out)


if __name__ == "__main__":
    main()
