"""Line plots drawn with OpenCV (no matplotlib): panels of series on linear or log axes.

`render(panels)` returns an RGB uint8 image; `save_png` writes it; `loss_curves` draws a
training run's metrics.jsonl records (train loss terms and validation loss; the validation
pose errors in a second panel).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calligrax.errors import ConfigError
from calligrax.viz import figures

# Matplotlib's tab10, RGB.
PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_MARGIN = (70, 20, 36, 46)  # left, right, top, bottom [px]


@dataclass(frozen=True, eq=False)
class Series:
    """One line: x and y of equal length (non-finite points, and y <= 0 on a log axis, are gaps).

    Attributes:
      label: legend text (ASCII: cv2's fonts have no other glyphs).
      x, y: the points.
      color: RGB; default: the palette, by position in the panel.
    """

    label: str
    x: np.ndarray
    y: np.ndarray
    color: tuple[int, int, int] | None = None


@dataclass(frozen=True, eq=False)
class Panel:
    """One set of axes."""

    title: str
    series: tuple[Series, ...]
    log_y: bool = True
    xlabel: str = "step"


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Round tick values in [lo, hi], about `target` of them: 1, 2 or 5 times a power of ten apart."""
    if not hi > lo:
        return np.array([lo])
    raw = (hi - lo) / max(target - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10)), key=lambda v: abs(math.log(v / raw)))
    first = math.ceil(lo / step - 1e-9) * step
    return np.arange(first, hi + step * 1e-9, step)


def _log_ticks(lo: float, hi: float) -> np.ndarray:
    """Log10 tick positions in [lo, hi]: decades, with 2 and 5 below 3 decades, and round
    linear values below about one decade."""
    decades = range(math.floor(lo), math.ceil(hi) + 1)
    mults = (1,) if hi - lo >= 3 else (1, 2, 5)
    ticks = [d + math.log10(m) for d in decades for m in mults]
    ticks = [t for t in ticks if lo - 1e-9 <= t <= hi + 1e-9]
    if len(ticks) < 3:  # less than about a decade: round values, evenly spaced
        linear = nice_ticks(10.0**lo, 10.0**hi, 5)
        ticks = list(np.log10(linear[linear > 0]))
    return np.array(ticks)


def _fmt(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e4 or abs(value) < 1e-2:
        return f"{value:.0e}".replace("e-0", "e-").replace("e+0", "e")
    return f"{value:g}"


def _draw_panel(img: np.ndarray, panel: Panel, x0: int, y0: int, w: int, h: int) -> None:
    left, right, top, bottom = _MARGIN
    px0, px1, py0, py1 = x0 + left, x0 + w - right, y0 + top, y0 + h - bottom
    pts = []
    for s in panel.series:
        x, y = np.asarray(s.x, np.float64), np.asarray(s.y, np.float64)
        if x.shape != y.shape:
            raise ConfigError(f"plot series {s.label!r}: x {x.shape} and y {y.shape} differ")
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if panel.log_y else True)
        pts.append((x, np.log10(np.where(ok, y, 1.0)) if panel.log_y else y, ok))
    xs = np.concatenate([x[ok] for x, _, ok in pts]) if pts else np.zeros(0)
    ys = np.concatenate([y[ok] for _, y, ok in pts]) if pts else np.zeros(0)
    if xs.size == 0:
        xs, ys = np.array([0.0, 1.0]), np.array([0.0, 1.0])
    xlo, xhi = float(xs.min()), float(xs.max())
    ylo, yhi = float(ys.min()), float(ys.max())
    if xhi == xlo:
        xlo, xhi = xlo - 0.5, xhi + 0.5
    if yhi == ylo:
        ylo, yhi = ylo - 0.5, yhi + 0.5
    pad = 0.05 * (yhi - ylo)
    ylo, yhi = ylo - pad, yhi + pad

    def to_px(x, y):
        u = px0 + (np.asarray(x) - xlo) / (xhi - xlo) * (px1 - px0)
        v = py1 - (np.asarray(y) - ylo) / (yhi - ylo) * (py1 - py0)
        return u, v

    grey, dark = (225, 225, 225), (60, 60, 60)
    yticks = _log_ticks(ylo, yhi) if panel.log_y else nice_ticks(ylo, yhi)
    for t in yticks:
        _, v = to_px(xlo, t)
        cv2.line(img, (px0, int(round(v))), (px1, int(round(v))), grey, 1)
        label = _fmt(10.0**t if panel.log_y else t)
        (tw, th), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        cv2.putText(
            img, label, (px0 - tw - 6, int(round(v)) + th // 2), _FONT, 0.4, dark, 1, cv2.LINE_AA
        )
    for t in nice_ticks(xlo, xhi):
        u, _ = to_px(t, ylo)
        cv2.line(img, (int(round(u)), py0), (int(round(u)), py1), grey, 1)
        label = _fmt(t)
        (tw, th), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        cv2.putText(
            img, label, (int(round(u)) - tw // 2, py1 + th + 6), _FONT, 0.4, dark, 1, cv2.LINE_AA
        )
    cv2.rectangle(img, (px0, py0), (px1, py1), dark, 1)
    cv2.putText(img, panel.title, (px0, y0 + 22), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(panel.xlabel, _FONT, 0.4, 1)
    cv2.putText(
        img, panel.xlabel, ((px0 + px1 - tw) // 2, y0 + h - 8), _FONT, 0.4, dark, 1, cv2.LINE_AA
    )

    colors = [
        tuple(int(c) for c in (s.color or PALETTE[k % len(PALETTE)]))
        for k, s in enumerate(panel.series)
    ]
    for s, (x, y, ok), color in zip(panel.series, pts, colors, strict=True):
        u, v = to_px(x, y)
        uv = np.stack([u, v], axis=-1)
        # Split at gaps so a missing point never draws a line across it.
        for run in np.split(np.arange(len(x)), np.flatnonzero(~ok)):
            run = run[ok[run]]
            if len(run) == 1:
                cv2.circle(img, tuple(np.round(uv[run[0]]).astype(int)), 2, color, -1, cv2.LINE_AA)
            elif len(run) > 1:
                poly = np.round(uv[run] * 16).astype(np.int32)  # 4 fractional bits
                cv2.polylines(img, [poly], False, color, 2, cv2.LINE_AA, shift=4)

    # The legend, top right, on a white box over the lines.
    sizes = [cv2.getTextSize(s.label, _FONT, 0.4, 1)[0] for s in panel.series]
    if sizes:
        text_w = max(w for w, _ in sizes)
        row = max(h for _, h in sizes) + 8
        lx = px1 - text_w - 40
        cv2.rectangle(
            img, (lx - 4, py0 + 4), (px1 - 4, py0 + 8 + row * len(sizes)), (255, 255, 255), -1
        )
        for k, (s, color) in enumerate(zip(panel.series, colors, strict=True)):
            ly = py0 + 4 + row * (k + 1)
            cv2.line(img, (lx, ly - 4), (lx + 24, ly - 4), color, 2, cv2.LINE_AA)
            cv2.putText(img, s.label, (lx + 30, ly), _FONT, 0.4, dark, 1, cv2.LINE_AA)


def render(panels: Sequence[Panel], panel_size: tuple[int, int] = (560, 400)) -> np.ndarray:
    """The panels side by side on white -> RGB uint8 image (H, W * len(panels), 3).

    Args:
      panels: the axes to draw.
      panel_size: (width, height) of each panel [px].
    """
    w, h = panel_size
    img = np.full((h, w * max(len(panels), 1), 3), 255, np.uint8)
    for k, panel in enumerate(panels):
        _draw_panel(img, panel, k * w, 0, w, h)
    return img


def loss_curves(records: Sequence[dict], path: str | os.PathLike, title: str = "") -> Path:
    """Draws a run's metrics records: train loss terms + validation loss (log y), and the
    validation pose errors, to a PNG."""
    terms = ("loss", "mae_t", "mse_t", "mae_r", "mse_r", "mse_image", "kl")

    def column(split: str, key: str) -> tuple[np.ndarray, np.ndarray]:
        rows = [r for r in records if r.get("split") == split and key in r]
        return (np.array([r["step"] for r in rows], float), np.array([r[key] for r in rows], float))

    train = [Series(k, *column("train", k)) for k in terms if column("train", k)[0].size]
    val = column("val", "loss")
    if val[0].size:
        train.append(Series("val loss", *val, color=(0, 0, 0)))
    panels = [Panel(f"{title} loss terms (train; val: z = mu)".strip(), tuple(train))]
    errors = [
        Series(label, *column("val", key))
        for key, label in (
            ("trans_rmse_mm", "val translation RMSE [mm]"),
            ("rot_err_deg", "val rotation [deg]"),
        )
        if column("val", key)[0].size
    ]
    if errors:
        panels.append(Panel("validation pose error (teacher-forced)", tuple(errors)))
    return figures.save_png(path, render(panels))
