"""Figures: x-y plots as the character reads, grids, PNG colour order, MP4 round trip."""

from __future__ import annotations

import stat

import cv2
import numpy as np
import pytest

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import io
from calligrax.errors import ConfigError
from calligrax.task import glyphs
from calligrax.viz import figures

BOX = glyphs.WritingBox()

# --------------------------------------------------------------------------------------------
# Figures (no engine).


def test_xy_plot_reads_like_the_character():
    # A pen-down stroke 40 mm above the box centre (+x = the character's top), from the
    # character's left (+y) to its right: row (0.5 - 0.4) * 300 = 30, columns 60 .. 240.
    y = np.linspace(0.03, -0.03, 50)
    xy = np.stack([np.full_like(y, 0.42 + 0.04), y], axis=1)
    down = np.ones(50, bool)
    down[:5] = False  # the first 5 points (columns 60 .. 76) are pen-up: not drawn
    # A rollout 20 mm below the centre (row 0.7 * 300 = 210).
    roll = xy - [0.06, 0.0]
    image = figures.xy_plot(xy, down, [(roll, np.ones(50, bool))], BOX, 300)
    assert image.shape == (300, 300, 3) and image.dtype == np.uint8
    blue = np.all(np.abs(image.astype(int) - figures.EXPERT_RGB) < 40, axis=-1)
    red = np.all(np.abs(image.astype(int) - figures.ROLLOUT_RGB) < 40, axis=-1)
    rows, cols = np.nonzero(blue)
    assert abs(rows.mean() - 30) < 1.5
    assert 78 <= cols.min() <= 84 and 236 <= cols.max() <= 242
    rows, cols = np.nonzero(red)
    assert abs(rows.mean() - 210) < 1.5 and cols.min() <= 62
    titled = figures.xy_plot(xy, down, [], BOX, 300, title="U+4E00")
    assert titled.shape[0] > 300


def test_pen_down_segments():
    xy = np.arange(16.0).reshape(8, 2)
    down = np.array([1, 1, 0, 0, 1, 0, 1, 1], bool)
    segs = figures.pen_down_segments(xy, down)
    assert [s[:, 0].tolist() for s in segs] == [[0, 2], [8], [12, 14]]
    assert figures.pen_down_segments(xy, np.zeros(8, bool)) == []
    with pytest.raises(ConfigError):
        figures.pen_down_segments(xy, down[:3])


def test_grid_places_tiles_row_by_row():
    tiles = [np.full((10, 12, 3), v, np.uint8) for v in (10, 20, 30)]
    image = figures.grid(tiles, cols=2, pad=4, frames=[None, (0, 255, 0), None])
    # 2 columns, 2 rows of 10x12 tiles with 4 px between and around.
    assert image.shape == (4 + 2 * 14, 4 + 2 * 16, 3)
    assert np.all(image[4:14, 4:16] == 10)
    assert np.all(image[8:10, 24:26] == 20)  # inside the second tile, within its frame
    assert np.all(image[4, 20:32] == (0, 255, 0))  # its frame
    assert np.all(image[18:28, 4:16] == 30)  # row 2, column 1
    assert np.all(image[18:28, 20:32] == 255)  # the empty cell stays white
    grey = figures.grid([np.zeros((5, 5), np.uint8)], cols=3, labels=["a"])
    assert grey.ndim == 3 and grey.shape[1] == 4 + 9
    with pytest.raises(ConfigError, match="differ in shape"):
        figures.grid([tiles[0], np.zeros((3, 3), np.uint8)], cols=2)


def test_save_png_keeps_rgb_order_and_grey(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red
    figures.save_png(tmp_path / "a.png", rgb)
    back = cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED)
    assert back.shape == (4, 6, 3) and np.all(back[..., 2] == 200) and np.all(back[..., 0] == 0)
    grey = np.arange(24, dtype=np.uint8).reshape(4, 6)
    figures.save_png(tmp_path / "sub" / "g.png", grey)
    np.testing.assert_array_equal(
        cv2.imread(str(tmp_path / "sub" / "g.png"), cv2.IMREAD_UNCHANGED), grey
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "sub"]  # no temp files


def test_mp4_round_trip(tmp_path):
    path = tmp_path / "v.mp4"
    with figures.Mp4Writer(path, 20.0, (32, 24)) as writer:
        for k in range(6):
            frame = np.zeros((24, 32, 3), np.uint8)
            frame[..., 0] = 40 * k  # red ramps up
            writer.write(frame)
        with pytest.raises(ConfigError, match="expected uint8"):
            writer.write(np.zeros((32, 24, 3), np.uint8))
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 6 and frames[0].shape == (24, 32, 3)
    assert abs(float(frames[5][..., 2].mean()) - 200) < 12  # BGR on disk: red is channel 2
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]


def test_mp4_interrupted_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with figures.Mp4Writer(tmp_path / "v.mp4", 20.0, (16, 16)) as writer:
            writer.write(np.zeros((16, 16, 3), np.uint8))
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    return n


def test_two_writers_of_one_video_both_finish(tmp_path):
    path = tmp_path / "same.mp4"  # two `write ... --video same.mp4` at once
    first = figures.Mp4Writer(path, 20.0, (16, 16))
    second = figures.Mp4Writer(path, 20.0, (16, 16))
    for _ in range(3):
        first.write(np.zeros((16, 16, 3), np.uint8))
        second.write(np.full((16, 16, 3), 255, np.uint8))
    second.write(np.full((16, 16, 3), 255, np.uint8))
    first.close()
    assert _frames(path) == 3
    second.close()  # the last to finish wins, whole
    assert _frames(path) == 4
    assert [p.name for p in tmp_path.iterdir()] == ["same.mp4"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io.UMASK
