"""The in-graph IK against mink: its SE(3) pieces, its box QP, and whole solves."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import qpsolvers
from mink.lie import SE3, SO3
from mujoco import mjx

from calligrax import geometry
from calligrax.world import ik, scene


@pytest.fixture(scope="module")
def model():
    return scene.load_model()


def _tip(model, q_7):
    data = mujoco.MjData(model)
    data.qpos[:7] = q_7  # the pen's slide relaxed
    mujoco.mj_kinematics(model, data)
    return scene.pen_pose(model, data)


def _cases(model, seed: int):
    """(q, target, kind) of 240 states: 200 nearby targets, 20 far ones, 20 pushing at a limit."""
    rng = np.random.default_rng(seed)
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    out = []
    for i in range(240):
        q = scene.HOME_QPOS + rng.normal(0, 0.3, 7)
        if i < 220:
            near = i < 200
            q_goal = q + rng.normal(0, 0.01 if near else 0.15, 7)
            kind = "near" if near else "far"
        else:
            j = (1, 3, 5)[i % 3]
            q[j] = lo[j] + 0.002 if i % 2 else hi[j] - 0.002
            q_goal = q.copy()
            q_goal[j] += -0.05 if i % 2 else 0.05
            kind = "limit"
        out.append((q, _tip(model, q_goal), kind))
    return out


def _solve_all(model, cases, cfg, dtype):
    ids = scene.scene_ids(model)
    m = mjx.put_model(model)
    fn = jax.jit(jax.vmap(lambda q, t: ik.graph_solve(m, ids.tip_site, q, t, cfg)))
    q = jnp.asarray(np.stack([c[0] for c in cases]), dtype)
    t = jnp.asarray(np.stack([c[1] for c in cases]), dtype)
    return np.asarray(fn(q, t), np.float64)


def _mink_all(model, cases, cfg):
    solver = ik.IKSolver(model, cfg)
    return np.stack([solver.solve(q, t) for q, t, _ in cases])


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_one_step_equals_minks_solve_ik(model, dtype):
    cfg = ik.IKConfig(iterations=1)
    cases = _cases(model, 0)
    with jax.enable_x64(dtype == "float64"):
        ours = _solve_all(model, cases, cfg, getattr(jnp, dtype))
    theirs = _mink_all(model, cases, cfg)
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    cases_q = np.stack([c[0] for c in cases])
    step_lo = -ik.LIMIT_GAIN * (cases_q - lo)
    step_hi = ik.LIMIT_GAIN * (hi - cases_q)
    dq = theirs - cases_q
    active = ((dq < step_lo + 1e-9) | (dq > step_hi - 1e-9)).any(axis=1)
    kinds = np.array([c[2] for c in cases])
    assert active[kinds == "limit"].all() and not active[kinds == "near"].any()
    err = np.abs(ours - theirs).max(axis=1)
    # float64: mink's problem and solution to round-off. float32: its round-off on top, which
    # grows with the step (far targets step up to 0.5 rad).
    near_tol, far_tol, limit_tol = (1e-6, 1e-6, 1e-4) if dtype == "float64" else (2e-5, 5e-4, 1e-4)
    assert err[~active & (kinds == "near")].max() < near_tol
    assert err[~active & (kinds == "far")].max() < far_tol
    assert err[active].max() < limit_tol
    if dtype == "float64":
        assert err.max() < 1e-8  # in fact equal to round-off


def test_iterated_solves_reach_the_same_tip_pose(model):
    cfg = ik.IKConfig()
    cases = _cases(model, 1)
    ours = _solve_all(model, cases, cfg, jnp.float32)
    theirs = _mink_all(model, cases, cfg)
    for q_ours, q_theirs in zip(ours, theirs, strict=True):
        a, b = _tip(model, q_ours), _tip(model, q_theirs)
        assert np.linalg.norm(a[:3] - b[:3]) < 1e-5  # 0.01 mm
        assert abs(abs(a[3:] @ b[3:]) - 1) < 1e-8
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    assert ((ours >= lo - 1e-6) & (ours <= hi + 1e-6)).all()


def test_box_qp_equals_daqp():
    rng = np.random.default_rng(2)
    solve = jax.jit(lambda H, c, lo, hi: ik.solve_box_qp(H, c, lo, hi, 6))
    n_active = 0
    with jax.enable_x64(True):
        for _ in range(100):
            A = rng.normal(size=(7, 7))
            H = A @ A.T + rng.uniform(1e-3, 1.0) * np.eye(7)
            c = rng.normal(size=7) * 3
            lo, hi = -rng.uniform(0, 1, 7), rng.uniform(0, 1, 7)
            want = qpsolvers.solve_qp(H, c, lb=lo, ub=hi, solver="daqp")
            got = np.asarray(solve(H, c, lo, hi))
            n_active += int(((want <= lo + 1e-9) | (want >= hi - 1e-9)).sum())
            np.testing.assert_allclose(got, want, atol=1e-8)
    assert n_active > 100  # the bounds were in play


def test_se3_pieces_equal_minks():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for angle in (0.0, 1e-5, 0.01, 0.3, 0.49, 0.51, 1.0, 2.5):
            axis = rng.normal(size=3)
            w = angle * axis / np.linalg.norm(axis)
            xi = np.r_[rng.normal(size=3) * 0.1, w]
            T = SE3.exp(xi)
            ours_log = np.asarray(
                ik.se3_log(jnp.asarray(T.wxyz_xyz[:4]), jnp.asarray(T.wxyz_xyz[4:]))
            )
            np.testing.assert_allclose(ours_log, T.log(), atol=1e-10)
            np.testing.assert_allclose(
                np.asarray(geometry.so3_log(jnp.asarray(T.wxyz_xyz[:4]))),
                SO3(T.wxyz_xyz[:4]).log(),
                atol=1e-12,
            )
            # mink returns the identity at exactly zero rotation; below 0.01 rad its closed form
            # loses digits to cancellation (1 - cos), where our series does not.
            if angle > 0:
                np.testing.assert_allclose(
                    np.asarray(ik.se3_ljacinv(jnp.asarray(xi))),
                    SE3.ljacinv(xi),
                    atol=1e-10 if angle >= 0.01 else 1e-7,
                )
