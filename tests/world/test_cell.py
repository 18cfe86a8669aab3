"""The writing cell: mink IK, the servo, and the expert executed in C MuJoCo with ink."""

from __future__ import annotations

import copy
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from calligrax import expert as expert_cli
from calligrax import geometry
from calligrax.task import expert, glyphs, metrics
from calligrax.world import cell, ik, ink, scene, servo


@pytest.fixture(scope="module")
def model():
    return scene.load_model()


def _fk_tip(model, q):
    data = mujoco.MjData(model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    return scene.pen_pose(model, data)


def test_ik_reaches_writing_poses_within_a_tenth_of_a_millimetre(model):
    solver = ik.IKSolver(model)
    rng = np.random.default_rng(0)
    q = np.asarray(scene.HOME_QPOS, np.float64)
    # Walk the pen down to the paper and around the writing box, 5 mm per control step.
    target = _fk_tip(model, q)
    for _ in range(120):
        goal = np.array([0.42 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        step = goal - target[:3]
        target = target.copy()
        target[:3] += step * min(1.0, 0.005 / np.linalg.norm(step))
        target[3:] = geometry.lean_quaternion(np.deg2rad(10) * rng.standard_normal(2) / 2)
        q = solver.solve(q, target)
    pos_err, rot_err = solver.tip_error(q, target)
    assert pos_err < 1e-4 and np.rad2deg(rot_err) < 0.1
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    assert ((q >= lo - 1e-9) & (q <= hi + 1e-9)).all()
    np.testing.assert_allclose(_fk_tip(model, q)[:3], target[:3], atol=1e-4)


def test_solve_batch_equals_single_solves(model):
    solver = ik.IKSolver(model)
    q0 = np.tile(np.asarray(scene.HOME_QPOS, np.float32), (3, 1))
    pose = np.tile(_fk_tip(model, scene.HOME_QPOS), (3, 1)).astype(np.float32)
    pose[:, 0] += np.array([0.0, 0.004, -0.004])
    batch = solver.solve_batch(q0, pose)
    for b in range(3):
        np.testing.assert_allclose(batch[b], solver.solve(q0[b], pose[b]), atol=1e-6)


def test_servo_setpoints_interpolate_with_velocity_feed_forward(model):
    lag = servo.lag_seconds(model)
    np.testing.assert_allclose(lag, 0.1)  # kv/kp of every actuator (facts table section 5)
    q0, q1 = np.zeros(7), np.full(7, 0.05)
    ctrl = servo.substep_ctrl(q0, q1, lag, 25, 0.05)
    assert ctrl.shape == (25, 7)
    # The last setpoint is q1 plus lag x velocity (1 rad/s here).
    np.testing.assert_allclose(ctrl[-1], q1 + 0.1 * 1.0)
    np.testing.assert_allclose(np.diff(ctrl, axis=0), 0.05 / 25)


@pytest.fixture(scope="module")
def written_hito(model):
    g = glyphs.load_glyph("人")
    plan = expert.plan(g, start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model))
    return g, plan, cell.execute(model, plan)


def test_expert_tracks_its_plan(written_hito):
    _, plan, result = written_hito
    track_mm = result.tracking_error_m() * 1e3
    assert np.median(track_mm) < 1.5 and track_mm.max() < 4.0
    # Steps into each press: the search for the paper (1.5 mm a step below the lagging tip)
    # takes the first two of them.
    into_T = np.zeros(len(plan.pen_down_T), int)
    for t in range(1, len(into_T)):
        into_T[t] = into_T[t - 1] + 1 if plan.pen_down_T[t] and plan.pen_down_T[t - 1] else 0
    pressed = plan.pen_down_T & (into_T >= 2)
    compression = result.compression_T[pressed]
    assert (compression > 0.5e-3).all()  # the pen stays on the paper through every stroke
    assert abs(np.median(compression) - plan.style.press_depth) < 0.1e-3


def test_written_character_matches_kanjivg(written_hito, model):
    g, _, result = written_hito
    image = ink.box_image(result.canvas_HxW, (0.42, 0.0), 0.1, (0.42, 0.0), ink.InkConfig())
    assert image.shape == (200, 200) and image.dtype == np.uint8
    score = metrics.score_canvas(image, g, 0.1)
    assert score["completion"] and score["chamfer_mm"] < 1.5
    # No ink where the pen travels lifted: between the strokes' ends nothing is written.
    assert (image < 128).mean() < 0.15


def test_cli_unknown_character_is_one_line_error():
    out = subprocess.run(
        [sys.executable, "-m", "calligrax.expert", "☃", "--out", "/nonexistent/x.png"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "U+2603" in lines[0] and "Traceback" not in out.stderr


def test_cli_bad_box_size(tmp_path):
    from calligrax.errors import ConfigError  # noqa: PLC0415

    with pytest.raises(ConfigError, match="box-size"):
        expert_cli.main(["永", "--box-size", "0.5", "--out", str(tmp_path / "w.png")])
    assert not (tmp_path / "w.png").exists()


def test_cli_checks_its_arguments_before_the_arm_moves(tmp_path):
    from calligrax.errors import ConfigError  # noqa: PLC0415

    with pytest.raises(ConfigError, match=r"--style-seed -1: must be an integer >= 0"):
        expert_cli.main(["永", "--style-seed", "-1", "--out", str(tmp_path / "w.png")])
    with pytest.raises(ConfigError, match=r"w.jpg: expected a .png file name"):
        expert_cli.main(["永", "--out", str(tmp_path / "w.jpg")])
    (tmp_path / "d.png").mkdir()
    with pytest.raises(ConfigError, match=r"d.png is a folder"):
        expert_cli.main(["永", "--out", str(tmp_path / "d.png")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png"]


def _sheet_moved(model, dz: float):
    moved = copy.copy(model)
    moved.body_pos[scene.scene_ids(model).paper_body, 2] += dz
    return moved


def test_expert_presses_by_feel_whatever_the_sheet_height(model):
    # The expert plans for the nominal sheet; on a sheet 1.5 mm higher or lower it still
    # presses with its target compression, because it presses by feel (calligrax.task.press).
    g = glyphs.load_glyph("一")
    plan = expert.plan(g, start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model))
    medians, canvases = [], []
    for dz in (-0.0015, 0.0, 0.0015):
        result = cell.execute(_sheet_moved(model, dz), plan)
        medians.append(
            np.median(result.compression_T[plan.pen_down_T & (result.compression_T > 0)])
        )
        canvases.append(result.canvas_HxW)
    assert np.ptp(medians) < 0.2e-3, medians
    # Below the target by the arm's own height error while it moves (0.2 mm along 一).
    assert abs(medians[1] - plan.style.press_depth) < 0.25e-3
    # The same press writes the same stroke width: as much ink on each sheet (within 10 %).
    ink_area = [float((c > 0.5).sum()) for c in canvases]
    assert np.ptp(ink_area) < 0.1 * np.mean(ink_area), ink_area
