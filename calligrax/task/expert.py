"""The scripted calligrapher: a character in, a time series of 6-DoF pen poses out.

The expert writes like a person with a brush, stroke by stroke in KanjiVG order: it
travels at a safe height to above the stroke's start, presses down to its press depth,
follows the stroke with a minimum-jerk speed profile (slow in, fast in the middle, slow
out), lifts, and goes on to the next stroke; it finishes lifted. The pen leans along the
direction of travel, as a brush handle leans ahead of its tip.

Poses are what every other part of calligrax calls a pen pose: the `pen_tip` site
position in metres (world frame) and its orientation quaternion (w, x, y, z) with w >= 0.
The site's z axis points from the tip up the pen, so a vertical pen is the identity and a
lean of angle a towards the unit horizontal direction d is the rotation about z x d by a.

A `Style` drawn from a style seed makes the demonstrations of one character alike but not
identical: overall speed, a smooth spatial jitter, the lean, and the press depth (which
sets the ink width through `calligrax.world.ink`).

    python -m calligrax.expert 永 --out written.png
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from calligrax import geometry
from calligrax.task import glyphs


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """The calligrapher's habits; a `Style` varies some of them per demonstration.

    Attributes:
      control_hz: rate of the pose series, Hz.
      speed: mean pen speed along a stroke, m/s (the minimum-jerk peak is 1.875x).
      travel_speed: mean pen speed in the air between strokes, m/s.
      safe_height: tip height above the paper while travelling, m.
      press_depth: commanded depth of the tip below the paper surface while writing, m.
      lean_deg: lean of the pen along the direction of travel, degrees.
      press_time: time to go down from the safe height to the press depth, s.
      lift_time: time to lift back to the safe height, s.
      min_stroke_time: the shortest time for one stroke (dots), s.
      hold_time: time held still at the start and at the end, s.
      lean_smoothing: std of the Gaussian that smooths the lean over time, s.
      point_spacing: KanjiVG units between sampled stroke points.
    """

    control_hz: float = 20.0
    speed: float = 0.05
    travel_speed: float = 0.12
    safe_height: float = 0.012
    press_depth: float = 0.0015
    lean_deg: float = 10.0
    press_time: float = 0.3
    lift_time: float = 0.25
    min_stroke_time: float = 0.35
    hold_time: float = 0.25
    lean_smoothing: float = 0.12
    point_spacing: float = 0.5


@dataclasses.dataclass(frozen=True)
class StyleConfig:
    """Spread of the human-like variation between demonstrations (standard deviations)."""

    speed_log_std: float = 0.12
    jitter_m: float = 0.0004
    jitter_wavelength_m: float = 0.03
    offset_m: float = 0.0005
    scale_std: float = 0.015
    lean_std_deg: float = 3.0
    press_std_m: float = 0.0002


@dataclasses.dataclass(frozen=True)
class Style:
    """One demonstration's style, drawn from a style seed by `sample_style`.

    Attributes:
      seed: the style seed.
      speed_scale: multiplies the writing and travel speeds.
      lean_deg: pen lean, degrees.
      press_depth: commanded press depth, m.
      scale: scale of the character about the box centre.
      offset_xy: shift of the whole character, m.
      jitter_m: amplitude of the smooth per-stroke spatial jitter, m.
      jitter_wavelength_m: wavelength of that jitter along the stroke, m.
    """

    seed: int
    speed_scale: float = 1.0
    lean_deg: float = 10.0
    press_depth: float = 0.0015
    scale: float = 1.0
    offset_xy: tuple[float, float] = (0.0, 0.0)
    jitter_m: float = 0.0
    jitter_wavelength_m: float = 0.03


def nominal_style(cfg: ExpertConfig = ExpertConfig()) -> Style:
    """The style with no variation (seed -1)."""
    return Style(seed=-1, lean_deg=cfg.lean_deg, press_depth=cfg.press_depth)


def sample_style(
    seed: int, cfg: ExpertConfig = ExpertConfig(), spread: StyleConfig = StyleConfig()
) -> Style:
    """Draws a style from `seed` (NumPy's PCG64: the same seed gives the same style anywhere)."""
    rng = np.random.default_rng(seed)
    return Style(
        seed=int(seed),
        speed_scale=float(np.exp(spread.speed_log_std * rng.standard_normal())),
        lean_deg=float(cfg.lean_deg + spread.lean_std_deg * rng.standard_normal()),
        press_depth=float(
            max(0.3 * cfg.press_depth, cfg.press_depth + spread.press_std_m * rng.standard_normal())
        ),
        scale=float(1.0 + spread.scale_std * rng.standard_normal()),
        offset_xy=tuple(float(v) for v in spread.offset_m * rng.standard_normal(2)),
        jitter_m=spread.jitter_m,
        jitter_wavelength_m=spread.jitter_wavelength_m,
    )


@dataclasses.dataclass(frozen=True)
class Plan:
    """The expert's pose series for one character.

    Attributes:
      char: the character.
      control_hz: rate of the series, Hz.
      pose_Tx7: target pen pose per control step: tip xyz (m, world) + quaternion wxyz.
      pen_down_T: True where the tip is commanded below the paper surface.
      stroke_T: index of the stroke being written (press, stroke and lift), -1 travelling.
      style: the style it was written in.
      stroke_paths: per stroke, the (N, 2) world-xy path the pen follows while pressed.
    """

    char: str
    control_hz: float
    pose_Tx7: np.ndarray
    pen_down_T: np.ndarray
    stroke_T: np.ndarray
    style: Style
    stroke_paths: tuple[np.ndarray, ...]

    @property
    def num_steps(self) -> int:
        return int(self.pose_Tx7.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_steps / self.control_hz


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling 10t^3 - 15t^4 + 6t^5 on [0, 1] (zero speed and acceleration at both ends)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))


def _steps(duration_s: float, hz: float) -> np.ndarray:
    """Normalized times (0, 1] of the control steps that cover `duration_s` (at least one)."""
    n = max(1, int(np.ceil(duration_s * hz - 1e-9)))
    return np.arange(1, n + 1) / n


def _resample_by_arc_length(path_Nx2: np.ndarray, s_K: np.ndarray) -> np.ndarray:
    """Points at arc lengths `s_K` (metres) along a polyline."""
    seg = np.linalg.norm(np.diff(path_Nx2, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    x = np.interp(s_K, cum, path_Nx2[:, 0])
    y = np.interp(s_K, cum, path_Nx2[:, 1])
    return np.stack([x, y], axis=1)


def _path_length(path_Nx2: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path_Nx2, axis=0), axis=1).sum())


def _jitter(path_Nx2: np.ndarray, style: Style, rng: np.random.Generator) -> np.ndarray:
    """Adds a smooth random displacement (two sinusoids per axis along arc length) plus a small offset."""
    if style.jitter_m <= 0.0:
        return path_Nx2
    seg = np.linalg.norm(np.diff(path_Nx2, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = 2 * np.pi / style.jitter_wavelength_m
    phase = rng.uniform(0, 2 * np.pi, size=(2, 2))
    freq = rng.uniform(0.6, 1.6, size=(2, 2)) * k
    disp = np.stack(
        [
            np.sin(freq[a, 0] * s + phase[a, 0]) + 0.5 * np.sin(freq[a, 1] * s + phase[a, 1])
            for a in range(2)
        ],
        axis=1,
    )
    return path_Nx2 + style.jitter_m * (disp / 1.5 + rng.standard_normal(2))


def _smooth_lean(xyz_Tx3: np.ndarray, lean_rad: float, sigma_steps: float) -> np.ndarray:
    """Lean vectors (T, 2) along the direction of horizontal travel, held when still, Gaussian-smoothed."""
    vel = np.diff(xyz_Tx3[:, :2], axis=0, prepend=xyz_Tx3[:1, :2])
    speed = np.linalg.norm(vel, axis=1)
    direction = np.zeros_like(vel)
    last = np.zeros(2)
    moving = speed > 1e-5
    for t in range(len(vel)):  # host-side, once per plan: hold the last direction while still
        if moving[t]:
            last = vel[t] / speed[t]
        direction[t] = last
    # The pen starts vertical (as at the home pose); the smoothing below eases the lean in.
    lean = lean_rad * direction
    if sigma_steps > 0:
        half = int(np.ceil(3 * sigma_steps))
        kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_steps) ** 2)
        kernel /= kernel.sum()
        padded = np.pad(lean, ((half, half), (0, 0)), mode="edge")
        lean = np.stack([np.convolve(padded[:, a], kernel, mode="valid") for a in range(2)], axis=1)
    return lean


def plan(
    glyph: glyphs.Glyph,
    box: glyphs.WritingBox = glyphs.WritingBox(),
    style: Style | None = None,
    cfg: ExpertConfig = ExpertConfig(),
    start_tip_3: Sequence[float] = (0.4, 0.0, 0.28),
    paper_z: float = 0.0005,
) -> Plan:
    """Plans the pen poses that write `glyph` in `box`.

    Args:
      glyph: the character's strokes (KanjiVG units).
      box: where on the paper to write (world metres).
      style: the demonstration's style (default: `nominal_style(cfg)`).
      cfg: the expert's configuration.
      start_tip_3: where the tip is at the start (world, m); the first pose is this point.
      paper_z: world height of the paper's top surface, m.

    Returns:
      A `Plan` sampled at `cfg.control_hz`.
    """
    style = style or nominal_style(cfg)
    rng = np.random.default_rng(None if style.seed < 0 else style.seed + 7919)
    hz = cfg.control_hz
    center = np.asarray(box.center_xy, np.float64)
    z_up = paper_z + cfg.safe_height
    z_down = paper_z - style.press_depth
    v_write = cfg.speed * style.speed_scale
    v_travel = cfg.travel_speed * style.speed_scale

    paths = []
    for stroke in glyph.strokes:
        xy = box.to_world(stroke.points_Nx2)
        xy = center + style.scale * (xy - center) + np.asarray(style.offset_xy)
        paths.append(_jitter(xy, style, rng))

    xyz: list[np.ndarray] = []
    stroke_id: list[np.ndarray] = []

    def emit(points_Kx3: np.ndarray, sid: int) -> None:
        xyz.append(points_Kx3)
        stroke_id.append(np.full(len(points_Kx3), sid))

    def move_to(target_3: np.ndarray, speed: float, min_time: float) -> None:
        here = xyz[-1][-1]
        dist = float(np.linalg.norm(target_3 - here))
        tau = _steps(max(min_time, 1.875 * dist / speed if dist > 0 else 0.0), hz)
        emit(here + min_jerk(tau)[:, None] * (target_3 - here), -1)

    start = np.asarray(start_tip_3, np.float64)
    emit(np.repeat(start[None], max(1, int(round(cfg.hold_time * hz))), axis=0), -1)
    for sid, path in enumerate(paths):
        above = np.array([path[0, 0], path[0, 1], z_up])
        move_to(above, v_travel, 0.4)
        # Press down over press_time; the ink starts when the tip crosses the surface.
        tau = _steps(cfg.press_time, hz)
        pts = above + min_jerk(tau)[:, None] * (np.array([*path[0], z_down]) - above)
        emit(pts, sid)
        # Follow the stroke by arc length with a minimum-jerk profile.
        length = _path_length(path)
        duration = max(cfg.min_stroke_time, length / v_write)
        tau = _steps(duration, hz)
        xy = _resample_by_arc_length(path, length * min_jerk(tau))
        emit(np.concatenate([xy, np.full((len(xy), 1), z_down)], axis=1), sid)
        tau = _steps(cfg.lift_time, hz)
        end = np.array([*path[-1], z_down])
        emit(end + min_jerk(tau)[:, None] * (np.array([*path[-1], z_up]) - end), sid)
    hold = xyz[-1][-1]
    emit(np.repeat(hold[None], max(1, int(round(cfg.hold_time * hz))), axis=0), -1)

    xyz_Tx3 = np.concatenate(xyz)
    lean = _smooth_lean(xyz_Tx3, np.deg2rad(style.lean_deg), cfg.lean_smoothing * hz)
    pose = np.concatenate([xyz_Tx3, geometry.lean_quaternion(lean)], axis=1)
    return Plan(
        char=glyph.char,
        control_hz=hz,
        pose_Tx7=pose,
        pen_down_T=xyz_Tx3[:, 2] < paper_z,
        stroke_T=np.concatenate(stroke_id),
        style=style,
        stroke_paths=tuple(paths),
    )
