"""KanjiVG glyphs: strokes sampled by arc length, the writing box and reference renders.

Stroke data come from KanjiVG (c) Ulrich Apel and contributors, licensed CC BY-SA 3.0
(https://kanjivg.tagaini.net), installed by the `kanjivg` PyPI package as
`kanji/<5-hex-digit codepoint>.svg` at the top of site-packages. Each SVG has a 109x109
viewBox and one `<path>` per stroke, in stroke order, with the stroke type in `kvg:type`.

Coordinates here are KanjiVG units: u to the right, v down, both in [0, 109].
`WritingBox` maps them onto the paper (world frame, metres); `render_reference` draws them
into the writing-box PNG convention (row 0 = character top, column 0 = character left).
Everything is NumPy on the host: glyphs feed the scripted expert, the metrics and the
policy's conditioning, none of which needs to trace through this.
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import cv2
import numpy as np
from svg.path import Arc, CubicBezier, Linear, Move, QuadraticBezier, parse_path

from calligrax.errors import ConfigError, GlyphParseError, UnknownCharacterError

KANJIVG_SIZE = 109.0
"""Side of the KanjiVG viewBox, in KanjiVG units."""

KANJIVG_ATTRIBUTION = (
    "Stroke data: KanjiVG (c) Ulrich Apel and contributors, CC BY-SA 3.0, "
    "https://kanjivg.tagaini.net"
)
"""Credit line that CC BY-SA 3.0 asks for wherever KanjiVG-derived data are shown."""

# Points per curved segment when tabulating arc length. KanjiVG segments are at most ~100
# units long, so a chord is <= 0.1 unit and the chord-sum length is within ~1e-5 of the
# true arc length even at the tightest hooks (checked against quadrature in the tests).
_DENSE_SAMPLES = 1024

# The one file-name form that is a plain glyph; variants look like `04e14-Kaisho.svg`.
_PLAIN_SVG_RE = re.compile(r"kanji/([0-9a-fA-F]{5})\.svg")

# svg.path silently stops at a character it does not know (it treats the rest as a comment),
# which would truncate a stroke without a word; anything outside this set is malformed.
_BAD_PATH_CHAR_RE = re.compile(r"[^MmZzLlHhVvCcSsQqTtAa0-9eE+\-.,\s]")

# Supersampling factor of `render_reference`: cv2 only draws whole-pixel line widths (in
# steps of 2), so draw 4x finer and area-average down to get widths right to ~0.25 px.
_SUPERSAMPLE = 4

# A guard against absurd data, not a real limit: a KanjiVG stroke at 0.5 spacing has ~400.
_MAX_POINTS = 1_000_000

_SPACING_MESSAGE = "spacing must be a positive finite number of KanjiVG units"


@dataclass(frozen=True, eq=False)
class Stroke:
    """One KanjiVG stroke, sampled uniformly by arc length.

    Compared by identity (it holds an array). The points array is read-only, so strokes
    can be shared through `load_glyph`'s cache.

    Attributes:
        points_Nx2: (N, 2) float64 points (u, v) in KanjiVG units (u right, v down), N >= 2,
            evenly spaced along the path; the first and last are the path's end points.
        kvg_type: KanjiVG stroke type such as '㇐' or '㇆/㇚'; '' where the file has none.
        length: arc length of the path, KanjiVG units.
        index: position in the glyph's stroke order, from 0.
    """

    points_Nx2: np.ndarray
    kvg_type: str
    length: float
    index: int

    def __post_init__(self) -> None:
        shape = np.shape(self.points_Nx2)
        if len(shape) != 2 or shape[1] != 2 or shape[0] < 2:
            raise GlyphParseError(
                f"stroke {self.index}: points_Nx2 must have shape (N >= 2, 2), got {shape}"
            )


@dataclass(frozen=True, eq=False)
class Glyph:
    """A character's strokes in stroke order.

    Attributes:
        char: the character, e.g. '永'.
        codepoint: `ord(char)`.
        strokes: the strokes, `strokes[i].index == i`.
    """

    char: str
    codepoint: int
    strokes: tuple[Stroke, ...]

    @property
    def num_strokes(self) -> int:
        """Number of strokes."""
        return len(self.strokes)


@dataclass(frozen=True)
class WritingBox:
    """The square on the paper that the 109x109 KanjiVG box is mapped onto.

    The character reads correctly for a writer at the robot base looking along +x:
    character top -> world +x, character right -> world -y, i.e.
    `x = cx + (0.5 - v / 109) * size` and `y = cy + (0.5 - u / 109) * size`.

    Attributes:
        center_xy: world (x, y) of the box centre, metres.
        size: side of the box, metres (> 0).
    """

    center_xy: tuple[float, float] = (0.42, 0.0)
    size: float = 0.1

    def __post_init__(self) -> None:
        size = _positive(self.size, "WritingBox.size must be a positive finite length in metres")
        object.__setattr__(self, "size", size)
        center = tuple(np.asarray(self.center_xy, dtype=np.float64).ravel())
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ConfigError(
                f"WritingBox.center_xy must be two finite numbers (x, y) in metres, "
                f"got {self.center_xy!r}"
            )
        object.__setattr__(self, "center_xy", (float(center[0]), float(center[1])))

    def to_world(self, points_Nx2: np.ndarray) -> np.ndarray:
        """Maps KanjiVG points onto the paper.

        Args:
            points_Nx2: (..., 2) points (u, v) in KanjiVG units.

        Returns:
            (..., 2) float64 world points (x, y), metres.
        """
        uv = _as_points(points_Nx2, "points_Nx2")
        cx, cy = self.center_xy
        x = cx + (0.5 - uv[..., 1] / KANJIVG_SIZE) * self.size
        y = cy + (0.5 - uv[..., 0] / KANJIVG_SIZE) * self.size
        return np.stack([x, y], axis=-1)

    def from_world(self, xy_Nx2: np.ndarray) -> np.ndarray:
        """Inverse of `to_world`.

        Args:
            xy_Nx2: (..., 2) world points (x, y), metres.

        Returns:
            (..., 2) float64 points (u, v) in KanjiVG units.
        """
        xy = _as_points(xy_Nx2, "xy_Nx2")
        cx, cy = self.center_xy
        u = (0.5 - (xy[..., 1] - cy) / self.size) * KANJIVG_SIZE
        v = (0.5 - (xy[..., 0] - cx) / self.size) * KANJIVG_SIZE
        return np.stack([u, v], axis=-1)


def _positive(value: float, message: str) -> float:
    """`value` as a float if it is a positive finite number, else ConfigError(message)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not (math.isfinite(number) and number > 0):
        raise ConfigError(f"{message}, got {value!r}")
    return number


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim < 1 or array.shape[-1] != 2:
        raise ConfigError(f"{name} must have shape (..., 2), got {array.shape}")
    return array


# --------------------------------------------------------------------------- files


@functools.lru_cache(maxsize=1)
def _kanjivg_files() -> dict[str, importlib.metadata.PackagePath]:
    """Character -> installed plain KanjiVG SVG (RECORD has ~11k entries: read it once)."""
    try:
        files = importlib.metadata.files("kanjivg")
    except importlib.metadata.PackageNotFoundError:
        files = None
    if files is None:
        raise UnknownCharacterError(
            "KanjiVG data not found: the kanjivg package is not installed (pip install kanjivg)"
        )
    index = {}
    for file in files:
        match = _PLAIN_SVG_RE.fullmatch(file.as_posix())
        if match:
            index[chr(int(match.group(1), 16))] = file
    if not index:
        raise UnknownCharacterError(
            "KanjiVG data not found: the kanjivg package lists no kanji/<codepoint>.svg files"
        )
    return index


@functools.lru_cache(maxsize=1)
def available_characters() -> frozenset[str]:
    """The characters KanjiVG covers (plain `kanji/xxxxx.svg` files, no variants)."""
    return frozenset(_kanjivg_files())


# --------------------------------------------------------------------------- parsing


def _local_name(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _is_kanjivg_namespace(uri: str) -> bool:
    # The files' DTD fixes http://kanjivg.tagaini.net but their root element declares
    # https://kanjivg.tagaini.net/; accept either spelling.
    return uri.split("://", 1)[-1].rstrip("/") == "kanjivg.tagaini.net"


def _kvg_type(element: ET.Element) -> str:
    for name, value in element.attrib.items():
        if name.startswith("{") and _local_name(name) == "type":
            if _is_kanjivg_namespace(name[1:].split("}", 1)[0]):
                return value
    return ""


def parse_svg(text: str, source: str) -> list[tuple[str, str]]:
    """Extracts the stroke paths of a KanjiVG SVG, in document (= stroke) order.

    Args:
        text: the SVG document.
        source: where it came from (a file name), for error messages.

    Returns:
        One (path data `d`, `kvg:type` or '') pair per `<path>` element.

    Raises:
        GlyphParseError: the text is not XML, has no `<path>`, or a path has no `d`.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as error:
        raise GlyphParseError(f"{source}: not a valid SVG/XML document ({error})") from error
    paths = [element for element in root.iter() if _local_name(element.tag) == "path"]
    if not paths:
        raise GlyphParseError(
            f"{source}: no stroke <path> elements (a KanjiVG SVG has one per stroke)"
        )
    strokes = []
    for number, element in enumerate(paths, start=1):
        d = element.get("d", "")
        if not d.strip():
            name = element.get("id", "no id")
            raise GlyphParseError(f"{source} stroke {number} ({name}): <path> has no 'd' data")
        strokes.append((d, _kvg_type(element)))
    return strokes


def _drawn_segments(d: str, source: str) -> list:
    """Parses path data into its drawing segments (no moves), validated."""
    if not isinstance(d, str):
        raise GlyphParseError(f"{source}: path data must be a string, got {type(d).__name__}")
    bad = _BAD_PATH_CHAR_RE.search(d)
    if bad:
        raise GlyphParseError(f"{source}: invalid character {bad.group()!r} in path data {d!r}")
    if d.lstrip()[:1] not in ("M", "m"):
        raise GlyphParseError(f"{source}: path data must start with a moveto (M/m), got {d!r}")
    try:
        segments = list(parse_path(d))
    except (ValueError, IndexError, AssertionError, TypeError) as error:
        # svg.path's own asserts (e.g. an arc flag that is not 0 or 1) carry no message.
        detail = str(error) or "bad command arguments"
        raise GlyphParseError(f"{source}: malformed path data {d!r} ({detail})") from error
    drawn = segments[1:]
    if not drawn:
        raise GlyphParseError(f"{source}: path data {d!r} draws nothing (only a moveto)")
    if any(isinstance(segment, Move) for segment in drawn):
        raise GlyphParseError(
            f"{source}: path data {d!r} has several subpaths; a stroke is one continuous subpath"
        )
    for segment in drawn:
        ends = (segment.start, segment.end)
        if not all(math.isfinite(z.real) and math.isfinite(z.imag) for z in ends):
            raise GlyphParseError(f"{source}: non-finite coordinate in path data {d!r}")
    return drawn


def _segment_points(segment) -> np.ndarray:
    """Dense complex points along one segment, t from 0 to 1 inclusive."""
    if isinstance(segment, Linear):
        return np.array([segment.start, segment.end])
    t = np.linspace(0.0, 1.0, _DENSE_SAMPLES + 1)
    if isinstance(segment, CubicBezier | QuadraticBezier):
        # Their `point` is plain polynomial arithmetic, so it takes an array of t.
        return np.asarray(segment.point(t), dtype=np.complex128)
    if isinstance(segment, Arc):
        return np.array([segment.point(float(ti)) for ti in t])
    raise GlyphParseError(f"unsupported path segment {segment!r}")


def _sample(d: str, spacing: float, source: str) -> tuple[np.ndarray, float]:
    """Returns ((N, 2) arc-length-uniform points, arc length), both in KanjiVG units."""
    spacing = _positive(spacing, _SPACING_MESSAGE)
    segments = _drawn_segments(d, source)
    # Absurd coordinates overflow here; the finiteness check below reports them.
    with np.errstate(over="ignore", invalid="ignore"):
        dense = np.concatenate(
            [_segment_points(segments[0])] + [_segment_points(s)[1:] for s in segments[1:]]
        )
        step = np.abs(np.diff(dense))
        arc = np.concatenate([[0.0], np.cumsum(step)])
    length = float(arc[-1])
    if not math.isfinite(length):
        raise GlyphParseError(f"{source}: path data {d!r} has a non-finite length")
    start = np.array([segments[0].start.real, segments[0].start.imag])
    end = np.array([segments[-1].end.real, segments[-1].end.imag])
    if length == 0.0:
        return np.stack([start, end]), 0.0
    # Fewest points whose spacing does not exceed `spacing`; the tolerance keeps an exact
    # multiple (a 10-unit line at spacing 0.5) from gaining a point to rounding.
    gaps = length / spacing
    if gaps > _MAX_POINTS:
        raise GlyphParseError(
            f"{source}: path data {d!r} is too long to sample ({length:.3g} units at spacing "
            f"{spacing:g} needs more than {_MAX_POINTS} points)"
        )
    num = max(2, math.ceil(gaps - 1e-9) + 1)
    # np.interp needs strictly increasing abscissae: drop repeated dense points.
    keep = np.concatenate([[True], step > 0.0])
    targets = np.linspace(0.0, length, num)
    points = np.stack(
        [
            np.interp(targets, arc[keep], dense[keep].real),
            np.interp(targets, arc[keep], dense[keep].imag),
        ],
        axis=-1,
    )
    points[0], points[-1] = start, end
    return points, length


def sample_path(d: str, spacing: float, source: str = "path data") -> np.ndarray:
    """Samples SVG path data uniformly by arc length.

    Args:
        d: SVG path data, one continuous subpath (any of M L H V C S Q T A Z, either case).
        spacing: largest distance along the path between neighbouring points, KanjiVG units.
            The points are `length / (N - 1)` apart, N the fewest that meets this.
        source: what the data belong to (file and stroke), for error messages.

    Returns:
        (N, 2) float64 points (u, v), N >= 2; the first and last are the path's end points.

    Raises:
        GlyphParseError: malformed path data, several subpaths, or nothing drawn.
        ConfigError: spacing not a positive finite number.
    """
    return _sample(d, spacing, source)[0]


# --------------------------------------------------------------------------- glyphs


def glyph_from_svg(text: str, char: str, source: str, spacing: float = 0.5) -> Glyph:
    """Builds a `Glyph` from the text of a KanjiVG-style SVG.

    Args:
        text: the SVG document.
        char: the character it draws.
        source: where the text came from (a file name), for error messages.
        spacing: largest point spacing along each stroke, KanjiVG units.

    Returns:
        The glyph, its strokes in document order.

    Raises:
        GlyphParseError: naming `source` and the stroke (from 1) for bad SVG or path data.
    """
    strokes = []
    for index, (d, kvg_type) in enumerate(parse_svg(text, source)):
        where = f"{source} stroke {index + 1}"
        points_Nx2, length = _sample(d, spacing, where)
        points_Nx2.setflags(write=False)
        strokes.append(Stroke(points_Nx2=points_Nx2, kvg_type=kvg_type, length=length, index=index))
    return Glyph(char=char, codepoint=ord(char), strokes=tuple(strokes))


def load_glyph(char: str, spacing: float = 0.5) -> Glyph:
    """Loads a character's strokes from KanjiVG.

    Args:
        char: exactly one character, e.g. '永'.
        spacing: largest point spacing along each stroke, KanjiVG units (0.5 units is
            about 0.46 mm in the default 0.1 m writing box).

    Returns:
        The glyph. Cached: the same (char, spacing) gives the same read-only object.

    Raises:
        UnknownCharacterError: `char` is not one character, or KanjiVG does not cover it.
        GlyphParseError: the KanjiVG file is unreadable or malformed.
    """
    if not isinstance(char, str) or len(char) != 1:
        count = f"{len(char)} characters" if isinstance(char, str) else type(char).__name__
        raise UnknownCharacterError(
            f"load_glyph needs exactly one character, got {char!r} ({count})"
        )
    files = _kanjivg_files()
    if char not in files:
        raise UnknownCharacterError(
            f"character {char!r} (U+{ord(char):04X}) is not in KanjiVG; KanjiVG covers "
            f"{len(files)} characters, e.g. try 永 or 書"
        )
    spacing = _positive(spacing, _SPACING_MESSAGE)
    return _load_glyph_cached(char, spacing)


@functools.lru_cache(maxsize=512)
def _load_glyph_cached(char: str, spacing: float) -> Glyph:
    file = _kanjivg_files()[char]
    path = file.locate()
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise GlyphParseError(f"{path}: cannot read KanjiVG file ({error})") from error
    return glyph_from_svg(text, char, str(path), spacing)


# --------------------------------------------------------------------------- rendering


def _cv2_thickness(width_px: float) -> int:
    """The cv2 `thickness` whose anti-aliased line is closest to `width_px` wide.

    OpenCV 5.1 (shift=4, LINE_AA) draws thickness 2k-1 and 2k both about 2k + 1.5 px wide,
    and thickness 1 about 1.4 px (measured); the tests check the resulting width.
    """
    k = round((width_px - 1.5) / 2.0)
    return 2 * k if k >= 1 else 1


def _stroke_coverage(points_Nx2: np.ndarray, size_px: int, width_units: float) -> np.ndarray:
    """(size_px, size_px) float32 ink coverage in [0, 1] of one stroke."""
    fine_px = size_px * _SUPERSAMPLE
    scale = fine_px / KANJIVG_SIZE
    canvas = np.zeros((fine_px, fine_px), dtype=np.uint8)
    # cv2 puts integer coordinates at pixel centres: pixel c spans [c - 0.5, c + 0.5].
    xy = np.asarray(points_Nx2, dtype=np.float64) * scale - 0.5
    fixed = np.round(xy * 16.0).astype(np.int32).reshape(-1, 1, 2)  # shift=4: 1/16 px
    thickness = _cv2_thickness(width_units * scale)
    cv2.polylines(canvas, [fixed], False, 255, thickness, cv2.LINE_AA, shift=4)
    coarse = cv2.resize(canvas, (size_px, size_px), interpolation=cv2.INTER_AREA)
    return coarse.astype(np.float32) / 255.0


def _check_render_args(size_px: int, width_units: float) -> None:
    if isinstance(size_px, bool) or not isinstance(size_px, int | np.integer) or size_px < 1:
        raise ConfigError(f"size_px must be a positive integer number of pixels, got {size_px!r}")
    _positive(width_units, "width_units must be a positive finite stroke width in KanjiVG units")


def _coverages(glyph: Glyph, size_px: int, width_units: float) -> np.ndarray:
    _check_render_args(size_px, width_units)
    size_px = int(size_px)
    if not glyph.strokes:
        return np.zeros((0, size_px, size_px), dtype=np.float32)
    return np.stack([_stroke_coverage(s.points_Nx2, size_px, width_units) for s in glyph.strokes])


def render_reference(glyph: Glyph, size_px: int = 200, width_units: float = 4.0) -> np.ndarray:
    """Draws the glyph as the reference image of the writing box.

    The 109x109 KanjiVG box fills the image: pixel column ~ u, row ~ v (row 0 = character
    top, column 0 = character left), the writing-box PNG convention. At the default 200 px
    for the default 0.1 m box a pixel is 0.5 mm, the ink canvas' texel.

    Args:
        glyph: the glyph.
        size_px: image side, pixels.
        width_units: full stroke width, KanjiVG units (KanjiVG's own SVGs use 3); round caps.

    Returns:
        (size_px, size_px) uint8 image, ink 0 on white 255, anti-aliased.
    """
    coverage_SxHxW = _coverages(glyph, size_px, width_units)
    ink_HxW = coverage_SxHxW.max(axis=0, initial=0.0)
    return np.round(255.0 * (1.0 - ink_HxW)).astype(np.uint8)


def stroke_masks(glyph: Glyph, size_px: int = 200, width_units: float = 4.0) -> np.ndarray:
    """One mask per stroke, in the pixel convention of `render_reference`.

    Args:
        glyph: the glyph.
        size_px: image side, pixels.
        width_units: full stroke width, KanjiVG units.

    Returns:
        (S, size_px, size_px) bool, True where the stroke covers at least half the pixel;
        their union is exactly where `render_reference` is darker than mid-grey (< 128).
    """
    return _coverages(glyph, size_px, width_units) >= 0.5


def render_stroke_guides(
    glyph: Glyph, size_px: int, width_units: float = 4.0, fade: float = 0.5
) -> np.ndarray:
    """One image per stroke that also shows which way the stroke goes.

    The stroke's ink coverage (as `render_reference` draws it) times 1 - fade * s, where s
    in [0, 1] is the arc-length position along the stroke of the centreline point nearest the
    pixel: full ink at the start, 1 - fade at the end. Why the fade: the policy conditioned on
    one stroke (`calligrax.policy.model.ModelConfig.stroke_guide`) must know at which end to press
    and which way to move, and a stroke's outline alone does not say.

    Args:
        glyph: the glyph.
        size_px: image side, pixels (the pixel convention of `render_reference`).
        width_units: full stroke width, KanjiVG units.
        fade: how much darker the start is than the end, in [0, 1).

    Returns:
        (S, size_px, size_px) float32 in [0, 1], 1 = ink at a stroke's start, 0 = paper.
    """
    if not 0.0 <= fade < 1.0:
        raise ConfigError(f"fade={fade}: must be in [0, 1)")
    coverage_SxHxW = _coverages(glyph, size_px, width_units)
    along_SxHxW = stroke_along(glyph, size_px)
    out = np.empty_like(coverage_SxHxW)
    for s, stroke in enumerate(glyph.strokes):
        shade = 1.0 - fade * along_SxHxW[s] / stroke.length
        out[s] = coverage_SxHxW[s] * shade.astype(np.float32)
    return out


def stroke_along(glyph: Glyph, size_px: int) -> np.ndarray:
    """Where along its stroke each pixel is: (S, size_px, size_px) float32, the arc length
    (KanjiVG units, from the stroke's start) of the centreline point nearest the pixel's
    centre, one image per stroke (the pixel convention of `render_reference`)."""
    _check_render_args(size_px, 1.0)
    centers = (np.arange(size_px, dtype=np.float64) + 0.5) * (KANJIVG_SIZE / size_px)
    u_P, v_P = (a.ravel() for a in np.meshgrid(centers, centers))  # pixel (row v, column u)
    out = np.empty((len(glyph.strokes), size_px, size_px), np.float32)
    for s, stroke in enumerate(glyph.strokes):
        pts = stroke.points_Nx2  # evenly spaced by arc length: point i sits at i / (N - 1)
        d2_PxN = (u_P[:, None] - pts[None, :, 0]) ** 2 + (v_P[:, None] - pts[None, :, 1]) ** 2
        along_P = np.argmin(d2_PxN, axis=1) / (len(pts) - 1) * stroke.length
        out[s] = along_P.reshape(size_px, size_px)
    return out
