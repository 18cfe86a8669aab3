"""Inverse kinematics: from a target pen pose to joint targets for our xArm7.

A `FrameTask` on the `pen_tip` site pulls the tip to the target pose, a `PostureTask`
towards the home configuration resolves the arm's seventh degree of freedom (and keeps the
elbow where it writes comfortably), and a `ConfigurationLimit` keeps every joint inside its
range. Each solve warm-starts from the previous joint target, so at the control rate the
target moves a few millimetres and `iterations` Gauss-Newton-like steps of mink's QP
converge to well under 0.1 mm.

Two solvers of the same problem:

- `IKSolver`: mink itself, NumPy on the host (the reference; the C MuJoCo cell uses it).
- `graph_solve`: the same QP built from MJX kinematics and solved in JAX, so it runs inside a
  jitted, vmapped rollout (`calligrax.world.engine`) without leaving the device. The QP is
  mink's for these tasks: H = W^T W + (damping + mu) I, c = -W^T e over the stacked weighted
  task rows, and the box -g (q - q_min) <= dq <= g (q_max - q) of `ConfigurationLimit`
  (gain g = 0.95). It is solved by a primal-dual active-set method with a fixed number of
  iterations, each a masked 7x7 Cholesky solve (docs/decisions.md#in-graph-ik).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mink
import mujoco
import numpy as np
from mujoco import mjx

from calligrax import geometry
from calligrax.world import scene

FRAME_LM_DAMPING = 1e-6
"""The FrameTask's Levenberg-Marquardt scale (mink's `lm_damping`), both solvers."""
LIMIT_GAIN = 0.95
"""mink's `ConfigurationLimit` gain: a step may cover this fraction of the way to a limit."""
BACKENDS = ("graph", "mink")
"""IK backends of a rollout: in the jitted graph (default) or mink on the host."""


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """mink task weights and solver settings.

    Attributes:
      position_cost: FrameTask translation cost (per metre of error).
      orientation_cost: FrameTask rotation cost (per radian of error).
      posture_cost: PostureTask cost towards the home configuration.
      damping: Levenberg-Marquardt damping of the QP (regularizes near singularities).
      iterations: QP steps per solve.
      dt: integration step of each QP velocity, s (mink's velocity-level formulation).
      solver: the qpsolvers backend of mink (`IKSolver`).
      qp_iterations: active-set iterations of the in-graph box QP (`graph_solve`).
    """

    position_cost: float = 1.0
    orientation_cost: float = 0.3
    posture_cost: float = 1e-3
    damping: float = 1e-4
    iterations: int = 3
    dt: float = 0.05
    solver: str = "daqp"
    qp_iterations: int = 6


class IKSolver:
    """Pen pose -> joint targets for one model; reusable across solves and seeds.

    The scene's configuration is the 7 arm joints and the pen's slide (nq = 8). `pen_tip` sits
    on the holder, so the slide's Jacobian column is zero and, held at 0 (its posture target
    and lower limit), it decouples from the QP: the arm's solution is the 7-joint one.

    Args:
      model: the scene's MjModel (`scene.load_model()`).
      cfg: task weights and solver settings.
    """

    def __init__(self, model: mujoco.MjModel, cfg: IKConfig = IKConfig()):
        n = len(scene.ARM_JOINTS)
        if model.nq != n + 1 or scene.scene_ids(model).qpos_adr != tuple(range(n)):
            raise ValueError(
                f"IKSolver expects the scene's 7 arm joints and pen slide, got nq={model.nq}"
            )
        self.cfg = cfg
        self.model = model
        self.configuration = mink.Configuration(model)
        self.tip_task = mink.FrameTask(
            frame_name=scene.PEN_TIP_SITE,
            frame_type="site",
            position_cost=cfg.position_cost,
            orientation_cost=cfg.orientation_cost,
            lm_damping=FRAME_LM_DAMPING,
        )
        self.posture_task = mink.PostureTask(model, cost=cfg.posture_cost)
        self.posture_task.set_target(np.append(np.asarray(scene.HOME_QPOS, np.float64), 0.0))
        self.tasks = [self.tip_task, self.posture_task]
        self.limits = [mink.ConfigurationLimit(model, gain=LIMIT_GAIN)]

    def solve(self, q_7: np.ndarray, pose_7: np.ndarray) -> np.ndarray:
        """Joint targets (7,) that put the pen at `pose_7`, starting from `q_7`.

        Args:
          q_7: starting joint configuration, rad (the previous target, for warm start).
          pose_7: target pen pose: tip xyz (m, world) + quaternion wxyz.

        Returns:
          Joint targets, rad, float64 (7,).
        """
        cfg = self.cfg
        self.configuration.update(np.append(np.asarray(q_7, np.float64), 0.0))
        wxyz = np.asarray(pose_7[3:], np.float64)
        target = mink.SE3.from_rotation_and_translation(
            mink.SO3(wxyz / np.linalg.norm(wxyz)), np.asarray(pose_7[:3], np.float64)
        )
        self.tip_task.set_target(target)
        for _ in range(cfg.iterations):
            vel = mink.solve_ik(
                self.configuration,
                self.tasks,
                cfg.dt,
                solver=cfg.solver,
                damping=cfg.damping,
                limits=self.limits,
            )
            self.configuration.integrate_inplace(vel, cfg.dt)
        return self.configuration.q[:7].copy()

    def solve_batch(self, q_Bx7: np.ndarray, pose_Bx7: np.ndarray) -> np.ndarray:
        """`solve` for every row: one host call per control step of a batched rollout."""
        q_Bx7 = np.asarray(q_Bx7)
        pose_Bx7 = np.asarray(pose_Bx7)
        out = np.empty(q_Bx7.shape, np.float64)
        for b in range(q_Bx7.shape[0]):
            out[b] = self.solve(q_Bx7[b], pose_Bx7[b])
        return out.astype(q_Bx7.dtype)

    def tip_error(self, q_7: np.ndarray, pose_7: np.ndarray) -> tuple[float, float]:
        """(position error m, orientation error rad) of the pen at `q_7` against `pose_7`."""
        self.configuration.update(np.append(np.asarray(q_7, np.float64), 0.0))
        T = self.configuration.get_transform_frame_to_world(scene.PEN_TIP_SITE, "site")
        pos_err = float(np.linalg.norm(T.translation() - pose_7[:3]))
        q_have = T.rotation().wxyz
        dot = abs(float(np.dot(q_have, pose_7[3:] / np.linalg.norm(pose_7[3:]))))
        return pos_err, float(2 * np.arccos(min(1.0, dot)))


# --------------------------------------------------------------------------------------------
# mink's QP in the graph.


def _skew(v_3: jax.Array) -> jax.Array:
    x, y, z = v_3[0], v_3[1], v_3[2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])


SERIES_BELOW = 0.5
"""Rotation angle, rad, below which SE(3) coefficients use their Taylor series (float32-safe)."""


def _theta_terms(w_3: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(theta^2, theta, series mask) of a rotation vector; theta is safe where the mask is set."""
    t2 = w_3 @ w_3
    small = t2 < SERIES_BELOW**2
    theta = jnp.sqrt(jnp.where(small, 1.0, t2))
    return t2, theta, small


def se3_log(quat_4: jax.Array, trans_3: jax.Array) -> jax.Array:
    """Twist (6,: v, omega) of the transform (quaternion wxyz, translation) (mink's `SE3.log`)."""
    w_3 = geometry.so3_log(quat_4)
    t2, theta, small = _theta_terms(w_3)
    s = _skew(w_3)
    half = 0.5 * theta
    # (1 - (theta/2) cot(theta/2)) / theta^2 and its series.
    coef = jnp.where(
        small,
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
        (1.0 - half * jnp.cos(half) / jnp.sin(half)) / jnp.where(small, 1.0, t2),
    )
    vinv_3x3 = jnp.eye(3) - 0.5 * s + coef * (s @ s)
    return jnp.concatenate([vinv_3x3 @ trans_3, w_3])


def se3_ljacinv(xi_6: jax.Array) -> jax.Array:
    """Inverse left Jacobian (6x6) of SE(3) at the twist (v, omega) (mink's `SE3.ljacinv`)."""
    v_3, w_3 = xi_6[:3], xi_6[3:]
    t2, theta, small = _theta_terms(w_3)
    st2 = jnp.where(small, 1.0, t2)
    t4 = st2 * st2
    sin, cos = jnp.sin(theta), jnp.cos(theta)
    beta = jnp.where(
        small,
        (1.0 / 12.0) * (1.0 + t2 / 60.0 * (1.0 + t2 / 42.0 * (1.0 + t2 / 40.0))),
        (1.0 - theta * sin / (2.0 * (1.0 - cos))) / st2,
    )
    W = _skew(w_3)
    jinv_3x3 = jnp.eye(3) - 0.5 * W + beta * (W @ W)
    # The translation block Q(v, omega) of mink's `_getQ`, its coefficients' series below
    # SERIES_BELOW (mink switches only at machine epsilon, where both agree).
    B = jnp.where(
        small,
        1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0,
        (theta - sin) / (st2 * theta),
    )
    C = jnp.where(
        small,
        -1.0 / 24.0 + t2 / 720.0 - t2 * t2 / 40320.0 + t2 * t2 * t2 / 3628800.0,
        (1.0 - 0.5 * st2 - cos) / t4,
    )
    D = jnp.where(
        small,
        1.0 / 120.0 - t2 / 2520.0 + t2 * t2 / 120960.0,
        (2.0 * theta - 3.0 * sin + theta * cos) / (2.0 * t4 * theta),
    )
    V = _skew(v_3)
    VW = V @ W
    WV = VW.T
    WVW = WV @ W
    VWW = VW @ W
    Q = 0.5 * V + B * (WV + VW + WVW) - C * (VWW - VWW.T - 3.0 * WVW) + D * (WVW @ W + W @ WVW)
    top = jnp.concatenate([jinv_3x3, -jinv_3x3 @ Q @ jinv_3x3], axis=1)
    bottom = jnp.concatenate([jnp.zeros((3, 3), xi_6.dtype), jinv_3x3], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def _quat_mul(a_4: jax.Array, b_4: jax.Array) -> jax.Array:
    aw, ax, ay, az = a_4
    bw, bx, by, bz = b_4
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def cholesky_solve(A_NxN: jax.Array, b_N: jax.Array) -> jax.Array:
    """x with A x = b for a small SPD A, by an unrolled Cholesky (static N; vmaps into fused ops)."""
    n = A_NxN.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A_NxN[j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, 1e-30))
        for i in range(j + 1, n):
            L[i][j] = (A_NxN[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b_N[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def solve_box_qp(
    H_NxN: jax.Array, c_N: jax.Array, lo_N: jax.Array, hi_N: jax.Array, iterations: int
) -> jax.Array:
    """argmin 1/2 x^T H x + c^T x subject to lo <= x <= hi, H SPD (N small and static).

    A primal-dual active-set method (Hintermueller, Ito and Kunisch 2002) from the clipped
    unconstrained minimizer: each iteration fixes the variables predicted at a bound and solves
    the rest exactly. Once the active set repeats, the iterate is the exact minimizer and stays.
    """
    n = c_N.shape[0]
    x = jnp.clip(cholesky_solve(H_NxN, -c_N), lo_N, hi_N)
    lam = jnp.zeros_like(c_N)  # bound multipliers: H x + c + lam = 0
    scale_N = jnp.diagonal(H_NxN)
    eye = jnp.eye(n, dtype=H_NxN.dtype)

    def iterate(_, x_lam):
        x, lam = x_lam
        at_hi = lam + scale_N * (x - hi_N) > 0
        at_lo = lam + scale_N * (x - lo_N) < 0
        fixed = at_hi | at_lo
        x_fixed = jnp.where(at_hi, hi_N, lo_N)
        free = ~fixed
        A = jnp.where(free[:, None] & free[None, :], H_NxN, 0.0) + eye * fixed
        rhs = jnp.where(free, -c_N - H_NxN @ jnp.where(fixed, x_fixed, 0.0), x_fixed)
        x = cholesky_solve(A, rhs)
        return x, jnp.where(fixed, -(H_NxN @ x + c_N), 0.0)

    x, _ = jax.lax.fori_loop(0, iterations, iterate, (x, lam))
    return jnp.clip(x, lo_N, hi_N)


def qp_problem(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    tip_site: int,
    target_7: jax.Array,
    posture_7: jax.Array,
    cfg: IKConfig,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """mink's IK QP (H 7x7, c 7, lo 7, hi 7) at `mjx_data`'s kinematics, for a pen target.

    `mjx_data` must hold `mjx.kinematics` of its qpos. The tasks are `IKSolver`'s: FrameTask
    (position_cost, orientation_cost, lm_damping `FRAME_LM_DAMPING`), PostureTask (posture_cost,
    target `posture_7`), ConfigurationLimit (`LIMIT_GAIN`), and the global `damping`.
    """
    q_7 = mjx_data.qpos[:7]
    pos_3 = mjx_data.site_xpos[tip_site]
    rot_3x3 = mjx_data.site_xmat[tip_site]
    quat_4 = geometry.mat_to_quat(rot_3x3)
    tq_4 = target_7[3:] / jnp.linalg.norm(target_7[3:])
    # Frame error e = log(T_b^-1 T_t), Jacobian -jlog(T_tb) J_body = -ljacinv(e) J_body.
    rel_quat_4 = _quat_mul(geometry.quat_conj(quat_4), tq_4)
    err_6 = se3_log(rel_quat_4, rot_3x3.T @ (target_7[:3] - pos_3))
    # Body Jacobian of the site: hinge columns (axis x (p - anchor), axis), in the site frame.
    axis_7x3 = mjx_data.xaxis[:7]
    jacp_7x3 = jnp.cross(axis_7x3, pos_3 - mjx_data.xanchor[:7])
    jac_body_6x7 = jnp.concatenate([jacp_7x3 @ rot_3x3, axis_7x3 @ rot_3x3], axis=1).T
    jac_frame_6x7 = -se3_ljacinv(err_6) @ jac_body_6x7
    cost_6 = jnp.array([cfg.position_cost] * 3 + [cfg.orientation_cost] * 3, q_7.dtype)
    w_frame_6x7 = cost_6[:, None] * jac_frame_6x7
    e_frame_6 = cost_6 * -err_6
    mu = FRAME_LM_DAMPING * (e_frame_6 @ e_frame_6)
    w_post = cfg.posture_cost
    e_post_7 = w_post * -(q_7 - posture_7)
    H = w_frame_6x7.T @ w_frame_6x7 + (w_post**2 + cfg.damping + mu) * jnp.eye(7, dtype=q_7.dtype)
    c = -(e_frame_6 @ w_frame_6x7 + w_post * e_post_7)
    lower_7 = mjx_model.jnt_range[:7, 0]
    upper_7 = mjx_model.jnt_range[:7, 1]
    lo = -LIMIT_GAIN * (q_7 - lower_7)
    hi = LIMIT_GAIN * (upper_7 - q_7)
    return H, c, lo, hi


def graph_solve(
    mjx_model: mjx.Model,
    tip_site: int,
    q_7: jax.Array,
    target_7: jax.Array,
    cfg: IKConfig = IKConfig(),
    posture_7: jax.Array | None = None,
) -> jax.Array:
    """Joint targets (7,) that put the pen at `target_7`, from `q_7`: `IKSolver.solve` in JAX.

    `cfg.iterations` QP steps, each from MJX kinematics at the current joints; pure, so it jits
    and vmaps over seeds inside a rollout. `mjx_model` is the scene's (7 hinge joints, then the
    pen's slide, held at 0 as in `IKSolver`).
    """
    if posture_7 is None:
        posture_7 = jnp.asarray(scene.HOME_QPOS, q_7.dtype)
    data0 = mjx.make_data(mjx_model)

    def step(q, _):
        d = mjx.kinematics(mjx_model, data0.replace(qpos=jnp.append(q, 0.0)))
        H, c, lo, hi = qp_problem(mjx_model, d, tip_site, target_7, posture_7, cfg)
        return q + solve_box_qp(H, c, lo, hi, cfg.qp_iterations), None

    q, _ = jax.lax.scan(step, q_7, None, length=cfg.iterations)
    return q
