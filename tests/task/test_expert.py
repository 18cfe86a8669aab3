"""The scripted calligrapher: geometry, timing, lean and style of its plans."""

from __future__ import annotations

import numpy as np
import pytest

from calligrax import geometry
from calligrax.task import expert, glyphs

CFG = expert.ExpertConfig()
PAPER_Z = 0.0005


def _axis_z(quat_Tx4: np.ndarray) -> np.ndarray:
    """Third column of the rotation matrix of each quaternion (the pen axis, tip -> up)."""
    w, x, y, z = quat_Tx4.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


@pytest.fixture(scope="module")
def plan_ei():
    return expert.plan(glyphs.load_glyph("永"), paper_z=PAPER_Z)


def test_quaternions_are_unit_and_canonical(plan_ei):
    q = plan_ei.pose_Tx7[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert (q[:, 0] > 0).all()


def test_starts_at_start_vertical_and_finishes_lifted(plan_ei):
    np.testing.assert_allclose(plan_ei.pose_Tx7[0, :3], [0.4, 0.0, 0.28])
    np.testing.assert_allclose(plan_ei.pose_Tx7[0, 3:], [1, 0, 0, 0], atol=1e-3)
    assert plan_ei.pose_Tx7[-1, 2] == pytest.approx(PAPER_Z + CFG.safe_height)
    assert not plan_ei.pen_down_T[-1]


def test_strokes_in_order_and_pressed(plan_ei):
    sid = plan_ei.stroke_T[plan_ei.stroke_T >= 0]
    assert (np.diff(sid) >= 0).all() and set(sid) == set(range(5))
    writing = plan_ei.pen_down_T & (
        np.abs(plan_ei.pose_Tx7[:, 2] - (PAPER_Z - CFG.press_depth)) < 1e-12
    )
    assert writing.sum() > 0.5 * plan_ei.pen_down_T.sum()
    # In the air the tip never dips below the paper.
    assert (plan_ei.pose_Tx7[~plan_ei.pen_down_T, 2] >= PAPER_Z - 1e-12).all()


def test_follows_the_strokes_in_the_box(plan_ei):
    box = glyphs.WritingBox()
    g = glyphs.load_glyph("永")
    for s, stroke in enumerate(g.strokes):
        on = (plan_ei.stroke_T == s) & (plan_ei.pose_Tx7[:, 2] < PAPER_Z - 0.9 * CFG.press_depth)
        xy = plan_ei.pose_Tx7[on, :2]
        ref = box.to_world(stroke.points_Nx2)
        d = np.linalg.norm(xy[:, None] - ref[None], axis=2).min(axis=1)
        assert d.max() < 2.5e-4  # on the stroke: within half the 0.46 mm sample spacing
        np.testing.assert_allclose(xy[-1], ref[-1], atol=1e-9)


def test_speed_is_smooth_and_bounded(plan_ei):
    v = np.linalg.norm(np.diff(plan_ei.pose_Tx7[:, :3], axis=0), axis=1) * CFG.control_hz
    assert v.max() < 2.0 * CFG.travel_speed * 1.2
    on = plan_ei.pen_down_T[1:] & plan_ei.pen_down_T[:-1]
    assert v[on].max() < 2.0 * CFG.speed


def test_pen_leans_along_the_direction_of_travel():
    # 一 is one left-to-right stroke: world -y. The pen axis (tip -> up) leans towards -y.
    p = expert.plan(glyphs.load_glyph("一"), paper_z=PAPER_Z)
    axis = _axis_z(p.pose_Tx7[:, 3:])
    mid = np.nonzero(p.stroke_T == 0)[0]
    mid = mid[len(mid) // 2]
    assert axis[mid, 1] < -0.5 * np.sin(np.deg2rad(CFG.lean_deg))
    np.testing.assert_allclose(np.rad2deg(np.arccos(axis[mid, 2])), CFG.lean_deg, atol=1.5)


def test_lean_quaternion_matches_rotation():
    lean = np.array([0.2, -0.1])
    axis = _axis_z(geometry.lean_quaternion(lean)[None])[0]
    angle = np.linalg.norm(lean)
    np.testing.assert_allclose(axis, [*(np.sin(angle) * lean / angle), np.cos(angle)], atol=1e-12)


def test_styles_reproduce_and_vary():
    g = glyphs.load_glyph("人")
    a = expert.plan(g, style=expert.sample_style(5))
    b = expert.plan(g, style=expert.sample_style(5))
    c = expert.plan(g, style=expert.sample_style(6))
    np.testing.assert_array_equal(a.pose_Tx7, b.pose_Tx7)
    assert a.num_steps != c.num_steps or not np.allclose(a.pose_Tx7, c.pose_Tx7)
    # Alike but not identical: the written paths stay within a few mm of the nominal ones.
    nominal = expert.plan(g)
    for pa, pn in zip(a.stroke_paths, nominal.stroke_paths):
        d = np.linalg.norm(pa[:, None] - pn[None], axis=2).min(axis=1)
        assert 1e-5 < d.max() < 0.004


def test_style_spread_is_sane():
    styles = [expert.sample_style(s) for s in range(200)]
    speed = np.array([s.speed_scale for s in styles])
    depth = np.array([s.press_depth for s in styles])
    assert 0.8 < np.median(speed) < 1.2 and speed.min() > 0.5
    assert depth.min() > 0 and abs(np.mean(depth) - CFG.press_depth) < 1e-4


def test_min_jerk_profile():
    tau = np.linspace(0, 1, 101)
    s = expert.min_jerk(tau)
    assert s[0] == 0 and s[-1] == 1 and (np.diff(s) >= 0).all()
    np.testing.assert_allclose(np.gradient(s, tau)[[0, -1]], 0.0, atol=2e-3)
