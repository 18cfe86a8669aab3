"""Evaluation figures drawn with OpenCV (no matplotlib): x-y plots, canvas grids, MP4 video.

All images are RGB uint8 (H, W, 3); `save_png` and `Mp4Writer` convert to OpenCV's BGR.

- `xy_plot`: tip paths in the writing box as the character reads (row 0 its top, column 0
  its left, the KanjiVG box filling the plot), expert in blue and closed-loop runs in red
  as in the paper's figures; only the pen-down stretches are drawn.
- `grid`: tiles (canvases, plots) in rows and columns, each with an optional caption and a
  coloured frame (e.g. green for a completed character, red for a failed one).
- `Mp4Writer`: frames to an MP4 file (`cv2.VideoWriter`, fourcc 'mp4v').

cv2's Hershey fonts have only ASCII glyphs, so captions name characters by codepoint
(`U+6C38`), not by the character itself.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from calligrax import io
from calligrax.errors import ConfigError
from calligrax.task import glyphs

EXPERT_RGB = (31, 119, 180)  # the paper's ground truth: blue
ROLLOUT_RGB = (214, 39, 40)  # the paper's inference: red
OK_RGB = (44, 160, 44)
FAIL_RGB = (214, 39, 40)
GRID_RGB = (225, 225, 225)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_CAPTION_PX = 18


def save_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Writes a grey (H, W) or RGB (H, W, 3) uint8 image as PNG, atomically.

    The bytes go to a temporary file in the same folder, renamed over `path` only when
    complete, so an interrupted write never leaves a half-written PNG.
    """
    path = Path(path)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ConfigError(f"{path}: expected a uint8 HxW or HxWx3 image, got {image.dtype}")
    ok, buf = cv2.imencode(
        ".png", image if image.ndim == 2 else np.ascontiguousarray(image[..., ::-1])
    )
    if not ok:
        raise ConfigError(f"could not encode {path} as PNG")
    return io.write_atomic(path, lambda f: f.write(buf.tobytes()))


def to_rgb(image: np.ndarray) -> np.ndarray:
    """A grey (H, W) or RGB (H, W, 3) uint8 image as RGB."""
    image = np.asarray(image, np.uint8)
    return np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 else image


def put_text(
    image: np.ndarray,
    text: str,
    origin_xy: tuple[int, int],
    rgb=(0, 0, 0),
    scale: float = 0.4,
    background=None,
) -> np.ndarray:
    """Draws ASCII `text` with its baseline-left at `origin_xy` (px), in place; returns image.

    With `background` (RGB), a filled box under the text keeps it readable on any picture.
    """
    if background is not None:
        (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
        x, y = origin_xy
        cv2.rectangle(image, (x - 2, y - h - 2), (x + w + 2, y + base), background, -1)
    cv2.putText(image, text, origin_xy, _FONT, scale, rgb, 1, cv2.LINE_AA)
    return image


def caption(image: np.ndarray, text: str, scale: float = 0.4) -> np.ndarray:
    """`image` (grey or RGB) as RGB with a white strip holding `text` on top."""
    image = to_rgb(image)
    strip = np.full((_CAPTION_PX, image.shape[1], 3), 255, np.uint8)
    put_text(strip, text, (3, _CAPTION_PX - 5), scale=scale)
    return np.concatenate([strip, image], axis=0)


def pen_down_segments(xy_Tx2: np.ndarray, down_T: np.ndarray) -> list[np.ndarray]:
    """The maximal pen-down stretches of a path: a list of (K, 2) arrays, K >= 1, in order."""
    xy = np.asarray(xy_Tx2)
    down = np.asarray(down_T, bool)
    if xy.shape != (len(down), 2):
        raise ConfigError(f"path {xy.shape} and pen-down flags {down.shape} do not match")
    edges = np.diff(np.concatenate([[0], down.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return [xy[a:b] for a, b in zip(starts, ends)]


def box_pixels(xy_Nx2: np.ndarray, box: glyphs.WritingBox, size_px: int) -> np.ndarray:
    """World xy (m) -> continuous (column, row) pixels of a size_px plot of the writing box."""
    return box.from_world(np.asarray(xy_Nx2, np.float64)) * (size_px / glyphs.KANJIVG_SIZE)


def xy_plot(
    expert_xy_Tx2: np.ndarray | None,
    expert_down_T: np.ndarray | None,
    rollouts: Sequence[tuple[np.ndarray, np.ndarray]],
    box: glyphs.WritingBox = glyphs.WritingBox(),
    size_px: int = 300,
    title: str = "",
    reference: glyphs.Glyph | None = None,
) -> np.ndarray:
    """Pen-down tip paths in the writing box, as the character reads.

    Args:
      expert_xy_Tx2: the expert's tip xy per control step, world m (None: no expert line).
      expert_down_T: its pen-down flags (T,) bool.
      rollouts: (tip_xy_Tx2 [world m], down_T [bool]) per closed-loop run, drawn in red, the
        first on top; several runs overlay.
      box: the writing box the plot covers.
      size_px: plot side, px.
      title: ASCII caption.
      reference: if given, its KanjiVG centrelines are drawn faintly grey underneath.

    Returns:
      RGB uint8 (size_px + caption, size_px, 3).
    """
    image = np.full((size_px, size_px, 3), 255, np.uint8)
    for k in range(1, 4):  # quarter lines of the box
        c = round(k * size_px / 4)
        cv2.line(image, (c, 0), (c, size_px - 1), GRID_RGB, 1)
        cv2.line(image, (0, c), (size_px - 1, c), GRID_RGB, 1)
    cv2.rectangle(image, (0, 0), (size_px - 1, size_px - 1), (160, 160, 160), 1)
    shift = 4  # sub-pixel precision of cv2's polylines: 1/16 px

    def draw(points_Kx2_px: np.ndarray, rgb, thickness: int) -> None:
        pts = np.round(points_Kx2_px * (1 << shift)).astype(np.int32)
        if len(pts) == 1:
            cv2.circle(image, tuple(pts[0]), 1 << shift, rgb, -1, cv2.LINE_AA, shift)
        else:
            cv2.polylines(image, [pts], False, rgb, thickness, cv2.LINE_AA, shift)

    if reference is not None:
        scale = size_px / glyphs.KANJIVG_SIZE
        for stroke in reference.strokes:
            draw(np.asarray(stroke.points_Nx2) * scale, (200, 200, 200), 3)
    for tip_xy, down in reversed(list(rollouts)):
        for seg in pen_down_segments(tip_xy, down):
            draw(box_pixels(seg, box, size_px), ROLLOUT_RGB, 1)
    if expert_xy_Tx2 is not None:
        for seg in pen_down_segments(expert_xy_Tx2, expert_down_T):
            draw(box_pixels(seg, box, size_px), EXPERT_RGB, 1)
    return caption(image, title) if title else image


def _frame(tile: np.ndarray, rgb, width: int) -> np.ndarray:
    out = tile.copy()
    if width > 0:
        out[:width], out[-width:], out[:, :width], out[:, -width:] = rgb, rgb, rgb, rgb
    return out


def grid(
    tiles: Sequence[np.ndarray],
    cols: int,
    labels: Sequence[str] | None = None,
    frames: Sequence[tuple[int, int, int] | None] | None = None,
    pad: int = 4,
    frame_px: int = 3,
) -> np.ndarray:
    """Tiles of one size in a grid, row by row, on white.

    Args:
      tiles: grey (H, W) or RGB (H, W, 3) uint8 images, all H x W.
      cols: tiles per row (>= 1); the last row may be short.
      labels: optional ASCII caption per tile.
      frames: optional frame colour (RGB) per tile, None for none.
      pad: white space between and around tiles, px.
      frame_px: frame width, px (drawn inside the tile).

    Returns:
      RGB uint8 image.
    """
    if not tiles:
        raise ConfigError("grid needs at least one tile")
    if cols < 1:
        raise ConfigError(f"grid cols={cols}: must be >= 1")
    rgb = [to_rgb(t) for t in tiles]
    shape = rgb[0].shape
    if any(t.shape != shape for t in rgb):
        raise ConfigError(f"grid tiles differ in shape: {sorted({t.shape for t in rgb})}")
    out_tiles = []
    for i, t in enumerate(rgb):
        colour = frames[i] if frames is not None else None
        t = _frame(t, colour, frame_px) if colour is not None else t
        out_tiles.append(caption(t, labels[i]) if labels is not None else t)
    h, w = out_tiles[0].shape[:2]
    cols = min(cols, len(out_tiles))
    rows = -(-len(out_tiles) // cols)
    image = np.full((pad + rows * (h + pad), pad + cols * (w + pad), 3), 255, np.uint8)
    for i, t in enumerate(out_tiles):
        r, c = divmod(i, cols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        image[y : y + h, x : x + w] = t
    return image


def _stack(images: Sequence[np.ndarray], pad: int, axis: int) -> np.ndarray:
    """Images joined along `axis` (1: side by side, 0: one above the other), RGB, aligned at
    the start of the other axis and padded with white to the largest, `pad` white px between."""
    rgb = [to_rgb(i) for i in images]
    other = 1 - axis
    size = max(i.shape[other] for i in rgb)
    parts = []
    for k, i in enumerate(rgb):
        if k and pad:
            gap = [0, 0, 3]
            gap[axis], gap[other] = pad, size
            parts.append(np.full(gap, 255, np.uint8))
        widths = [(0, 0), (0, 0), (0, 0)]
        widths[other] = (0, size - i.shape[other])
        parts.append(np.pad(i, widths, constant_values=255))
    return np.concatenate(parts, axis=axis)


def hstack(images: Sequence[np.ndarray], pad: int = 0) -> np.ndarray:
    """Images side by side (RGB), top-aligned, padded with white to the tallest."""
    return _stack(images, pad, axis=1)


def vstack(images: Sequence[np.ndarray], pad: int = 0) -> np.ndarray:
    """Images one above the other (RGB), left-aligned, padded with white to the widest."""
    return _stack(images, pad, axis=0)


def resize(image: np.ndarray, size_px: int, nearest: bool = False) -> np.ndarray:
    """A square image scaled to size_px x size_px (nearest-neighbour or area/linear)."""
    if image.shape[0] == size_px and image.shape[1] == size_px:
        return image
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if image.shape[0] > size_px else cv2.INTER_LINEAR
    return cv2.resize(image, (size_px, size_px), interpolation=interp)


class Mp4Writer:
    """RGB frames to an MP4 file (cv2.VideoWriter, fourcc 'mp4v'); use as a context manager.

    The file is written under a temporary name and renamed on a clean `close`, so an
    interrupted run leaves no truncated video under the final name.

    Args:
      path: the .mp4 to write.
      fps: frames per second.
      size_wh: (width, height) of every frame, px (even numbers play everywhere).

    Raises:
      ConfigError: the writer cannot be opened (no MP4 encoder in this OpenCV build).
    """

    def __init__(self, path: str | os.PathLike, fps: float, size_wh: tuple[int, int]):
        self.path = Path(path)
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        if not fps > 0 or min(self.size_wh) < 1:
            raise ConfigError(f"Mp4Writer: fps={fps} and size {self.size_wh} must be positive")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A name of its own: two writers of one video never share their temporary file.
        fd, tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.stem}.", suffix=".tmp.mp4"
        )
        os.close(fd)
        self._tmp = Path(tmp)
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        self._writer = cv2.VideoWriter(str(self._tmp), fourcc, float(fps), self.size_wh)
        if not self._writer.isOpened():
            self._tmp.unlink(missing_ok=True)
            raise ConfigError(f"cannot open an 'mp4v' video writer for {self.path}")
        self.frames = 0

    def write(self, frame_rgb: np.ndarray) -> None:
        """Appends one RGB uint8 frame of exactly `size_wh`."""
        frame = np.asarray(frame_rgb)
        if frame.shape != (self.size_wh[1], self.size_wh[0], 3) or frame.dtype != np.uint8:
            raise ConfigError(
                f"{self.path}: frame {frame.dtype}{frame.shape}, expected uint8 "
                f"({self.size_wh[1]}, {self.size_wh[0]}, 3)"
            )
        self._writer.write(np.ascontiguousarray(frame[..., ::-1]))
        self.frames += 1

    def close(self, keep: bool = True) -> None:
        """Finishes the file (renamed to `path` when `keep`, else deleted)."""
        self._writer.release()
        if keep:
            os.chmod(self._tmp, 0o666 & ~io.UMASK)  # mkstemp makes it private
            self._tmp.replace(self.path)
        else:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(keep=exc_type is None)
