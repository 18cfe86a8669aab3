"""Tests of calligrax.task.glyphs: KanjiVG loading, arc-length sampling, writing box, renders."""

from __future__ import annotations

import importlib.metadata
import math

import numpy as np
import pytest

import calligrax  # noqa: F401  (sets the CPU XLA flags before anything imports jax)
from calligrax.errors import ConfigError, GlyphParseError, UnknownCharacterError
from calligrax.task import glyphs

SIZE = glyphs.KANJIVG_SIZE


def _svg(*paths: str, kvg_ns: str = "http://kanjivg.tagaini.net") -> str:
    """A hand-made KanjiVG-style SVG; each entry of `paths` is a <path> element's attributes."""
    body = "".join(f"<path {attrs}/>" for attrs in paths)
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" xmlns:kvg="{kvg_ns}" '
        f'width="109" height="109" viewBox="0 0 109 109"><g>{body}</g></svg>'
    )


def _bezier_length(*controls: complex) -> float:
    """Arc length of a Bezier curve by 200-point Gauss-Legendre quadrature of |B'(t)|."""
    nodes, weights = np.polynomial.legendre.leggauss(200)
    t = 0.5 * (nodes + 1.0)
    degree = len(controls) - 1
    derivative = np.zeros_like(t, dtype=np.complex128)
    for i in range(degree):
        basis = math.comb(degree - 1, i) * t**i * (1 - t) ** (degree - 1 - i)
        derivative += degree * basis * (controls[i + 1] - controls[i])
    return float(0.5 * np.sum(weights * np.abs(derivative)))


def _max_turn_deg(points_Nx2: np.ndarray) -> float:
    """Largest direction change between consecutive chords, degrees."""
    chords = np.diff(points_Nx2, axis=0)
    angles = np.arctan2(chords[:, 1], chords[:, 0])
    turn = np.angle(np.exp(1j * np.diff(angles)))
    return float(np.degrees(np.max(np.abs(turn))))


# --------------------------------------------------------------------------- KanjiVG


@pytest.mark.parametrize(
    ("char", "count"), [("一", 1), ("人", 2), ("あ", 3), ("永", 5), ("書", 10)]
)
def test_stroke_counts(char, count):
    glyph = glyphs.load_glyph(char)
    assert glyph.char == char
    assert glyph.codepoint == ord(char)
    assert glyph.num_strokes == count
    assert [s.index for s in glyph.strokes] == list(range(count))
    for stroke in glyph.strokes:
        assert stroke.points_Nx2.dtype == np.float64
        assert stroke.points_Nx2.shape[1] == 2
        assert np.all((stroke.points_Nx2 >= 0) & (stroke.points_Nx2 <= SIZE))


def test_ei_stroke_order_and_types():
    glyph = glyphs.load_glyph("永")
    # From kanji/06c38.svg: kvg:type and the M of each stroke, in stroke order.
    assert [s.kvg_type for s in glyph.strokes] == ["㇔", "㇆/㇚", "㇇", "㇒", "㇏"]
    starts = [(45.5, 13.25), (31.75, 37.25), (14.25, 58.68), (81.22, 36.52), (58.0, 52.74)]
    for stroke, start in zip(glyph.strokes, starts, strict=True):
        np.testing.assert_array_equal(stroke.points_Nx2[0], start)
    # End points, summing the relative commands of s1 and s5 by hand.
    np.testing.assert_allclose(glyph.strokes[0].points_Nx2[-1], (56.25, 22.25), atol=1e-12)
    np.testing.assert_allclose(glyph.strokes[4].points_Nx2[-1], (93.5, 81.14), atol=1e-12)
    # s1 is one cubic: M45.5,13.25 c5.12,2.4 8.62,5.75 10.75,9.
    expected = _bezier_length(45.5 + 13.25j, 50.62 + 15.65j, 54.12 + 19j, 56.25 + 22.25j)
    assert glyph.strokes[0].length == pytest.approx(expected, rel=1e-6)


def test_hiragana_without_kvg_type_gives_empty_type():
    assert [s.kvg_type for s in glyphs.load_glyph("あ").strokes] == ["", "", ""]


def test_unknown_character():
    with pytest.raises(UnknownCharacterError) as info:
        glyphs.load_glyph("☃")
    message = str(info.value)
    assert "☃" in message
    assert "U+2603" in message
    assert f"covers {len(glyphs.available_characters())} characters" in message
    assert "永" in message


@pytest.mark.parametrize("bad", ["", "永書", "ab", 5])
def test_not_one_character(bad):
    with pytest.raises(UnknownCharacterError, match="exactly one character"):
        glyphs.load_glyph(bad)


def test_available_characters_are_plain_files_only():
    chars = glyphs.available_characters()
    files = importlib.metadata.files("kanjivg")
    plain = {
        f.stem
        for f in files
        if f.parent.name == "kanji" and f.suffix == ".svg" and "-" not in f.stem
    }
    variants = [f for f in files if f.suffix == ".svg" and "-" in f.stem]
    assert variants, "kanjivg ships variants; the filter below must matter"
    assert len(chars) == len(plain) > 6000
    assert all(len(c) == 1 for c in chars)
    assert {"一", "人", "あ", "永", "書"} <= chars
    assert "☃" not in chars


def test_load_glyph_is_cached_and_read_only():
    glyph = glyphs.load_glyph("永")
    assert glyphs.load_glyph("永") is glyph
    with pytest.raises(ValueError):
        glyph.strokes[0].points_Nx2[0, 0] = 0.0
    coarse = glyphs.load_glyph("永", spacing=2.0)
    assert coarse is not glyph
    assert len(coarse.strokes[1].points_Nx2) < len(glyph.strokes[1].points_Nx2)
    steps = np.linalg.norm(np.diff(coarse.strokes[1].points_Nx2, axis=0), axis=1)
    assert steps.max() <= 2.0


def test_bad_spacing():
    with pytest.raises(ConfigError, match="spacing"):
        glyphs.load_glyph("永", spacing=0.0)
    with pytest.raises(ConfigError, match="spacing"):
        glyphs.sample_path("M0,0 L1,0", float("nan"))


# --------------------------------------------------------------------------- sampling


def test_relative_line_known_length_and_spacing():
    points = glyphs.sample_path("m10,20 l30,40", 0.5)  # a 3-4-5 line: length 50
    assert points.shape == (101, 2)
    np.testing.assert_array_equal(points[0], (10, 20))
    np.testing.assert_array_equal(points[-1], (40, 60))
    np.testing.assert_allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), 0.5, atol=1e-12)
    np.testing.assert_allclose(points, glyphs.sample_path("M10,20 L40,60", 0.5), atol=1e-12)


def test_spacing_not_a_divisor_rounds_the_count_up():
    points = glyphs.sample_path("M0,0 L10,0", 3.0)  # ceil(10 / 3) = 4 gaps of 2.5
    np.testing.assert_allclose(points[:, 0], [0.0, 2.5, 5.0, 7.5, 10.0])
    assert glyphs.sample_path("M0,0 L1,0", 5.0).shape == (2, 2)


def test_horizontal_vertical_and_close():
    square = glyphs.sample_path("M0,0 H10 V10 h-10 v-10", 1.0)  # perimeter 40
    assert square.shape == (41, 2)
    for index, corner in [(10, (10, 0)), (20, (10, 10)), (30, (0, 10)), (40, (0, 0))]:
        np.testing.assert_allclose(square[index], corner, atol=1e-9)
    triangle = glyphs.sample_path("m5,5 h10 v10 z", 0.25)
    np.testing.assert_allclose(triangle, glyphs.sample_path("M5,5 H15 V15 Z", 0.25), atol=1e-12)
    np.testing.assert_array_equal(triangle[-1], (5, 5))  # Z returns to the start
    length = 20 + math.sqrt(200)
    assert len(triangle) == math.ceil(length / 0.25) + 1
    steps = np.linalg.norm(np.diff(triangle, axis=0), axis=1)
    assert steps.max() <= length / (len(triangle) - 1) + 1e-9


def test_cubic_length_endpoints_and_relative_form():
    absolute = glyphs.sample_path("M10,10 C30,10 40,30 40,60", 0.5)
    relative = glyphs.sample_path("M10,10 c20,0 30,20 30,50", 0.5)
    np.testing.assert_allclose(absolute, relative, atol=1e-12)
    length = _bezier_length(10 + 10j, 30 + 10j, 40 + 30j, 40 + 60j)
    assert len(absolute) == math.ceil(length / 0.5) + 1
    np.testing.assert_array_equal(absolute[[0, -1]], [(10, 10), (40, 60)])
    steps = np.linalg.norm(np.diff(absolute, axis=0), axis=1)
    gap = length / (len(absolute) - 1)
    # Chords of a gently curved path are within a hair of the arc-length step.
    assert steps.max() <= gap + 1e-9
    assert steps.min() >= 0.999 * gap
    assert steps.sum() == pytest.approx(length, rel=1e-4)


def test_smooth_cubic_continues_tangentially():
    # S reflects the previous control point (10,10) about (10,0) to (10,-10): the second
    # half is the first turned 180 degrees about (10,0), total length twice the first.
    smooth = glyphs.sample_path("M0,0 C0,10 10,10 10,0 S20,-10 20,0", 0.25)
    np.testing.assert_allclose(
        smooth, glyphs.sample_path("m0,0 c0,10 10,10 10,0 s10,-10 10,0", 0.25), atol=1e-9
    )
    np.testing.assert_allclose(
        smooth + smooth[::-1], np.broadcast_to((20, 0), smooth.shape), atol=1e-4
    )
    half = _bezier_length(0j, 10j, 10 + 10j, 10 + 0j)
    assert len(smooth) == math.ceil(2 * half / 0.25) + 1
    assert _max_turn_deg(smooth) < 10.0
    # The same curve with an explicit, non-reflected control point has a cusp at (10,0).
    cusp = glyphs.sample_path("M0,0 C0,10 10,10 10,0 C10,10 20,-10 20,0", 0.25)
    assert _max_turn_deg(cusp) > 90.0


def test_quadratic_and_smooth_quadratic():
    # T reflects the control point (5,10) about (10,0) to (15,-10).
    smooth = glyphs.sample_path("M0,0 Q5,10 10,0 T20,0", 0.25)
    np.testing.assert_allclose(smooth, glyphs.sample_path("m0,0 q5,10 10,0 t10,0", 0.25), atol=1e-9)
    np.testing.assert_allclose(
        smooth, glyphs.sample_path("M0,0 Q5,10 10,0 Q15,-10 20,0", 0.25), atol=1e-9
    )
    np.testing.assert_allclose(
        smooth + smooth[::-1], np.broadcast_to((20, 0), smooth.shape), atol=1e-4
    )
    half = _bezier_length(0j, 5 + 10j, 10 + 0j)
    assert len(smooth) == math.ceil(2 * half / 0.25) + 1
    assert _max_turn_deg(smooth) < 10.0
    # The curve peaks at t = 1/2 of the first quadratic: (5, 5).
    assert smooth[:, 1].max() == pytest.approx(5.0, abs=1e-3)


def test_arc_semicircle():
    points = glyphs.sample_path("M0,0 A10,10 0 0 1 20,0", 0.5)
    radius = np.linalg.norm(points - (10, 0), axis=1)
    np.testing.assert_allclose(radius, 10.0, atol=1e-4)
    assert len(points) == math.ceil(10 * math.pi / 0.5) + 1


def test_zero_length_path_gives_two_points():
    np.testing.assert_array_equal(glyphs.sample_path("M3,4 L3,4", 0.5), [(3, 4), (3, 4)])


@pytest.mark.parametrize(
    ("d", "why"),
    [
        ("", "must start with a moveto"),
        ("M0,0 L10", "malformed path data"),  # missing coordinate
        ("M0,0 L10,x", "invalid character 'x'"),
        ("M0,0 L10,0 x L20,0", "invalid character 'x'"),  # svg.path would drop the tail
        ("L10,10", "must start with a moveto"),
        ("M1,2", "draws nothing"),
        ("M0,0 L1,1 M5,5 L6,6", "several subpaths"),
        ("M0,0 Lnan,1", "invalid character 'n'"),
        ("M0,0 L1e999,0", "non-finite coordinate"),
        ("M0,0 A5,5 0 2 0 10,0", "malformed path data"),  # arc flags are 0 or 1
        ("M0,0 C1e308,0 -1e308,0 1,0", "too long to sample"),
        ("M0,0 C1e308,0 1e308,0 -1e308,0", "non-finite"),
    ],
)
def test_malformed_path_data(d, why):
    with pytest.raises(GlyphParseError, match="my.svg stroke 3") as info:
        glyphs.sample_path(d, 0.5, source="my.svg stroke 3")
    assert why in str(info.value)


# --------------------------------------------------------------------------- SVG


def test_parse_svg_paths_and_types():
    text = _svg('id="a-s1" kvg:type="㇐" d="M10,50 L99,50"', 'id="a-s2" d="M50,10 V99"')
    assert glyphs.parse_svg(text, "hand.svg") == [("M10,50 L99,50", "㇐"), ("M50,10 V99", "")]
    # The installed files' root element declares the https spelling of the namespace.
    text = _svg('kvg:type="㇑" d="M50,10 V99"', kvg_ns="https://kanjivg.tagaini.net/")
    assert glyphs.parse_svg(text, "hand.svg") == [("M50,10 V99", "㇑")]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (_svg(), "hand.svg: no stroke <path>"),
        ("<svg><path d='M0,0 L1,1'></svg>", "hand.svg: not a valid SVG"),
        (_svg('d="M0,0 L1,1"', 'id="x-s2"'), r"hand.svg stroke 2 \(x-s2\)"),
    ],
)
def test_parse_svg_errors(text, match):
    with pytest.raises(GlyphParseError, match=match):
        glyphs.parse_svg(text, "hand.svg")


def test_glyph_from_svg_names_file_and_stroke():
    text = _svg('d="M10,50 L99,50"', 'd="M50,10 L60"')
    with pytest.raises(GlyphParseError, match="hand.svg stroke 2"):
        glyphs.glyph_from_svg(text, "十", "hand.svg")
    glyph = glyphs.glyph_from_svg(_svg('kvg:type="㇐" d="M10,50 L99,50"'), "一", "hand.svg")
    assert glyph.num_strokes == 1
    assert glyph.strokes[0].length == pytest.approx(89.0)
    assert glyph.strokes[0].kvg_type == "㇐"


# --------------------------------------------------------------------------- writing box


def test_writing_box_corners_and_round_trip():
    box = glyphs.WritingBox(center_xy=(0.4, 0.02), size=0.2)
    corners_uv = np.array([[0, 0], [SIZE, 0], [0, SIZE], [SIZE, SIZE], [SIZE / 2, SIZE / 2]])
    expected_xy = [[0.5, 0.12], [0.5, -0.08], [0.3, 0.12], [0.3, -0.08], [0.4, 0.02]]
    np.testing.assert_allclose(box.to_world(corners_uv), expected_xy, atol=1e-15)
    uv = np.random.default_rng(0).uniform(-10, 120, size=(3, 7, 2))
    np.testing.assert_allclose(box.from_world(box.to_world(uv)), uv, atol=1e-12)
    assert box.to_world(uv).shape == (3, 7, 2)


def test_writing_box_default_and_validation():
    box = glyphs.WritingBox()
    assert box.center_xy == (0.42, 0.0)
    assert box.size == 0.1
    for size in (0.0, -0.1, float("inf")):
        with pytest.raises(ConfigError, match="WritingBox.size"):
            glyphs.WritingBox(size=size)
    with pytest.raises(ConfigError, match="center_xy"):
        glyphs.WritingBox(center_xy=(0.4, float("nan")))
    with pytest.raises(ConfigError, match=r"shape \(\.\.\., 2\)"):
        box.to_world(np.zeros((4, 3)))


def test_ichi_runs_from_plus_y_to_minus_y_at_constant_x():
    xy = glyphs.WritingBox().to_world(glyphs.load_glyph("一").strokes[0].points_Nx2)
    assert np.all(np.diff(xy[:, 1]) < 0)  # written left to right: +y -> -y
    assert np.ptp(xy[:, 0]) < 0.1 * np.ptp(xy[:, 1])
    assert np.ptp(xy[:, 1]) > 0.07  # spans most of the 0.1 m box


def test_top_of_sho_maps_to_larger_x():
    box = glyphs.WritingBox()
    glyph = glyphs.load_glyph("書")
    uv = np.concatenate([s.points_Nx2 for s in glyph.strokes])
    xy = box.to_world(uv)
    assert np.argmax(xy[:, 0]) == np.argmin(uv[:, 1])
    assert xy[:, 0].max() > box.center_xy[0] + 0.035
    top, bottom = glyph.strokes[0], glyph.strokes[-1]  # ㇕ of 聿 on top, last 一 of 日
    assert box.to_world(top.points_Nx2)[:, 0].mean() > box.to_world(bottom.points_Nx2)[:, 0].mean()
    assert np.all(np.abs(xy - box.center_xy) <= box.size / 2)


# --------------------------------------------------------------------------- rendering


def test_render_ichi_is_a_horizontal_band_starting_left():
    glyph = glyphs.load_glyph("一")
    image = glyphs.render_reference(glyph)
    assert image.shape == (200, 200)
    assert image.dtype == np.uint8
    assert image.max() == 255 and image.min() == 0
    scale = 200 / SIZE
    points = glyph.strokes[0].points_Nx2
    rows, cols = np.nonzero(image < 128)
    half_width = 2.0 * scale  # default width_units 4
    assert rows.min() >= points[:, 1].min() * scale - half_width - 1
    assert rows.max() <= points[:, 1].max() * scale + half_width + 1
    assert np.ptp(rows) < 0.15 * np.ptp(cols)
    assert cols.min() == pytest.approx(points[0, 0] * scale - half_width, abs=1.5)
    assert cols.min() < 25
    assert cols.max() == pytest.approx(points[-1, 0] * scale + half_width, abs=1.5)
    u0, v0 = points[0] * scale
    assert image[int(v0), int(u0)] < 64  # the stroke's start is inked


@pytest.mark.parametrize(
    ("size_px", "width_units"), [(200, 4.0), (109, 3.0), (64, 4.0), (400, 2.5)]
)
def test_render_stroke_width(size_px, width_units):
    glyph = glyphs.glyph_from_svg(_svg('d="M10,54.3 L99,54.3"'), "一", "hand.svg")
    image = glyphs.render_reference(glyph, size_px, width_units)
    ink_column = (255.0 - image[:, size_px // 2]) / 255.0
    assert ink_column.sum() == pytest.approx(width_units * size_px / SIZE, abs=0.35)


def test_render_round_caps():
    glyph = glyphs.glyph_from_svg(_svg('d="M20,54.5 L89,54.5"'), "一", "hand.svg")
    mask = glyphs.stroke_masks(glyph, 400, 8.0)[0]
    scale = 400 / SIZE
    radius = 4.0 * scale
    end_col, row = 89 * scale - 0.5, 54.5 * scale - 0.5
    beyond = round(end_col + 0.75 * radius)
    assert mask[round(row), beyond]  # the cap reaches past the end point
    # A square cap would ink these corners; a round one leaves them white.
    assert not mask[round(row + 0.75 * radius), beyond]
    assert not mask[round(row - 0.75 * radius), beyond]


def test_stroke_masks_match_render_and_strokes():
    glyph = glyphs.load_glyph("人")
    masks = glyphs.stroke_masks(glyph, 100, 4.0)
    assert masks.shape == (2, 100, 100)
    assert masks.dtype == bool
    np.testing.assert_array_equal(masks.any(axis=0), glyphs.render_reference(glyph, 100, 4.0) < 128)
    scale = 100 / SIZE
    for mask, stroke in zip(masks, glyph.strokes, strict=True):
        cols = np.clip((stroke.points_Nx2[:, 0] * scale).astype(int), 0, 99)
        rows = np.clip((stroke.points_Nx2[:, 1] * scale).astype(int), 0, 99)
        assert mask[rows, cols].all()  # every sampled point lies in its own stroke's mask
    # ㇒ (left-falling) lies left of ㇏ (right-falling).
    assert np.nonzero(masks[0])[1].mean() < np.nonzero(masks[1])[1].mean()


def test_render_argument_validation():
    glyph = glyphs.load_glyph("一")
    with pytest.raises(ConfigError, match="size_px"):
        glyphs.render_reference(glyph, 0)
    with pytest.raises(ConfigError, match="width_units"):
        glyphs.stroke_masks(glyph, 64, -1.0)
