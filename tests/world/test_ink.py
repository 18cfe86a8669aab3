"""The brush model: area, width, continuity, orientation, lift-off, all under jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.world import ink

CFG = ink.InkConfig()
deposit = jax.jit(ink.deposit_segment, static_argnames="cfg")
deposit_path = jax.jit(ink.deposit_path, static_argnames="cfg")


def _seg(canvas, a, b):
    return deposit(canvas, jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), cfg=CFG)


def test_canvas_geometry():
    assert CFG.size == 300
    canvas = ink.blank_canvas(CFG)
    assert canvas.shape == (300, 300) and canvas.dtype == jnp.float32


def test_disc_area_matches_radius():
    depth = 0.001
    r = CFG.radius_min + CFG.radius_per_depth * depth  # 2.0 mm
    canvas = _seg(ink.blank_canvas(CFG), [0.01, 0.02, -depth], [0.01, 0.02, -depth])
    area = float(canvas.sum()) * CFG.resolution**2
    np.testing.assert_allclose(area, np.pi * r**2, rtol=0.03)


def test_lifted_pen_leaves_no_ink():
    canvas = _seg(ink.blank_canvas(CFG), [0.0, 0.0, 0.0005], [0.01, 0.0, 0.002])
    assert float(canvas.sum()) == 0.0


def test_fast_segment_is_continuous_with_constant_width():
    # 12 mm in one control step (240 mm/s at 20 Hz): no gaps along the centreline.
    depth = 0.001
    canvas = np.asarray(_seg(ink.blank_canvas(CFG), [0.006, 0.0, -depth], [-0.006, 0.0, -depth]))
    # The segment runs along paper x, i.e. down the rows, at y = 0 (between cols 149 and 150).
    rows = slice(
        int((CFG.half_size - 0.005) / CFG.resolution), int((CFG.half_size + 0.005) / CFG.resolution)
    )
    column_band = canvas[rows, 145:155]
    assert (column_band.max(axis=1) == 1.0).all()
    width_m = canvas[rows].sum(axis=1) * CFG.resolution
    expected = 2 * (CFG.radius_min + CFG.radius_per_depth * depth)
    np.testing.assert_allclose(width_m, expected, atol=CFG.resolution)


def test_width_grows_with_depth_and_is_capped():
    widths = []
    for depth in (0.0002, 0.001, 0.002, 0.01):
        c = np.asarray(_seg(ink.blank_canvas(CFG), [0.0, -0.005, -depth], [0.0, 0.005, -depth]))
        widths.append(c[:, 150].sum() * CFG.resolution)
    assert widths[0] < widths[1] < widths[2]
    np.testing.assert_allclose(widths[3], 2 * CFG.radius_max, atol=CFG.resolution)


def test_depth_is_interpolated_along_the_segment_lift_off():
    # Pressed at the start, lifted at the end: ink only on the pressed part.
    c = np.asarray(_seg(ink.blank_canvas(CFG), [0.0, 0.01, -0.001], [0.0, -0.01, 0.001]))
    cols_inked = np.nonzero(c.max(axis=0) > 0)[0]
    # y from +10 mm (col ~130) to the zero-depth point at y = 0 (col ~150), plus the radius.
    assert cols_inked.min() < 130 and cols_inked.max() < 152


def test_orientation_matches_the_image_convention():
    # Paper +x (character top) -> small row index; paper +y (character left) -> small column.
    c = np.asarray(_seg(ink.blank_canvas(CFG), [0.05, 0.05, -0.001], [0.05, 0.05, -0.001]))
    r, col = np.unravel_index(np.argmax(c), c.shape)
    assert r < 60 and col < 60
    np.testing.assert_allclose(ink.texel_coords(jnp.array([0.05, 0.05]), CFG), [49.5, 49.5])


def test_edges_of_the_canvas_clip_safely():
    c = np.asarray(
        _seg(ink.blank_canvas(CFG), [0.0749, -0.0749, -0.001], [0.0749, -0.0749, -0.001])
    )
    assert c[0, -1] == 1.0 and c.sum() > 0


def test_max_combine_and_path_equals_segments():
    tips = jnp.array([[0.0, 0.0, -0.001], [0.003, 0.002, -0.0012], [0.006, 0.0, -0.0008]])
    by_path = deposit_path(ink.blank_canvas(CFG), tips, cfg=CFG)
    by_seg = _seg(_seg(ink.blank_canvas(CFG), tips[0], tips[1]), tips[1], tips[2])
    np.testing.assert_array_equal(np.asarray(by_path), np.asarray(by_seg))
    assert float(by_path.max()) == 1.0


def test_jit_equals_eager():
    a = jnp.array([0.01, -0.01, -0.0013])
    b = jnp.array([0.015, -0.004, -0.0009])
    eager = ink.deposit_segment(ink.blank_canvas(CFG), a, b, CFG)
    np.testing.assert_allclose(
        np.asarray(eager), np.asarray(_seg(ink.blank_canvas(CFG), a, b)), atol=1e-4
    )


def test_vmap_over_seeds():
    tips = jnp.array([[[0.0, 0.0, -0.001]] * 2, [[0.01, 0.01, 0.001]] * 2])  # (2 seeds, 2, 3)
    canvases = jax.jit(
        jax.vmap(lambda t: ink.deposit_segment(ink.blank_canvas(CFG), t[0], t[1], CFG))
    )(tips)
    assert canvases.shape == (2, 300, 300)
    assert float(canvases[0].sum()) > 0 and float(canvases[1].sum()) == 0


def test_box_image_default_is_exact_crop():
    canvas = np.zeros((300, 300), np.float32)
    canvas[50, 50] = 1.0
    canvas[249, 120] = 0.5
    img = ink.box_image(canvas, (0.42, 0.0), 0.1, (0.42, 0.0), CFG)
    assert img.shape == (200, 200)
    assert img[0, 0] == 0 and img[199, 70] == 128 and (img == 255).sum() == 200 * 200 - 2


def test_world_to_paper_inverts_pose():
    mat = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw 90 deg
    pos = np.array([0.42, 0.01, 0.0005])
    p_paper = np.array([[0.01, 0.02, -0.001]])
    p_world = pos + p_paper @ mat.T
    np.testing.assert_allclose(ink.world_to_paper(p_world, pos, mat), p_paper, atol=1e-12)


@pytest.mark.parametrize("bad", [dict(resolution=0.0), dict(window=1000)])
def test_bad_config_is_refused(bad):
    with pytest.raises(ValueError):
        ink.InkConfig(**bad)
