"""Rotations: every quaternion function of calligrax, wxyz, in one place.

Quaternions are (w, x, y, z), unit, with the canonical sign w >= 0 where a function says so;
q and -q are one rotation. NumPy functions take and return float64 arrays, JAX ones arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def lean_quaternion(lean_2: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) of pens leaning by vectors `lean` (..., 2): direction d, angle |lean| rad.

    The rotation takes the site z axis (up the pen) from world +z to (sin a d, cos a): the
    rotation about z x d = (-d_y, d_x, 0) by a. w = cos(a/2) > 0, so the sign is canonical.
    """
    lean_2 = np.asarray(lean_2, np.float64)
    angle = np.linalg.norm(lean_2, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2) * d = sin(a/2)/a * lean; the limit at a -> 0 is lean/2.
    coef = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    axis_scaled = np.concatenate([-lean_2[..., 1:2], lean_2[..., 0:1]], axis=-1) * coef
    zeros = np.zeros_like(angle)
    return np.concatenate([np.cos(half), axis_scaled, zeros], axis=-1)


def nearest_quaternion(q_pred_Bx4: jax.Array, q_Bx4: jax.Array) -> jax.Array:
    """Per sample, q or -q, whichever is nearer (in squared error) to the prediction."""
    dot_B = jnp.sum(q_pred_Bx4 * q_Bx4, axis=-1, keepdims=True)
    return jnp.where(dot_B >= 0, q_Bx4, -q_Bx4)


def canonicalize_pose(pose_x7: jax.Array) -> jax.Array:
    """Flips the quaternion part (..., 3:7) to w >= 0 (q and -q are the same rotation)."""
    quat = pose_x7[..., 3:]
    quat = jnp.where(quat[..., :1] < 0, -quat, quat)
    return jnp.concatenate([pose_x7[..., :3], quat], axis=-1)


def quat_mul(q_4: jax.Array, r_4: jax.Array) -> jax.Array:
    """Hamilton product q r of wxyz quaternions."""
    w1, v1 = q_4[0], q_4[1:]
    w2, v2 = r_4[0], r_4[1:]
    return jnp.concatenate([(w1 * w2 - v1 @ v2)[None], w1 * v2 + w2 * v1 + jnp.cross(v1, v2)])


def quat_conj(q_4: jax.Array) -> jax.Array:
    """Conjugate of a wxyz quaternion (the inverse rotation of a unit one)."""
    return q_4 * jnp.array([1.0, -1.0, -1.0, -1.0])


def so3_log(quat_4: jax.Array) -> jax.Array:
    """Rotation vector (3,) of a unit quaternion wxyz (mink's `SO3.log`)."""
    q = quat_4 * jnp.where(quat_4[0] < 0, -1.0, 1.0)
    v_3 = q[1:]
    n2 = v_3 @ v_3
    tiny = n2 < 1e-20
    n = jnp.sqrt(jnp.where(tiny, 1.0, n2))
    return jnp.where(tiny, 2.0 * v_3, 2 * jnp.arctan2(n, q[0]) * v_3 / n)


def axis_angle_quat(rot_3: jax.Array) -> jax.Array:
    """wxyz quaternion of the rotation vector rot [rad]; exactly (1, 0, 0, 0) for rot = 0."""
    angle = jnp.linalg.norm(rot_3)
    # sin(angle / 2) / angle = sinc(angle / 2pi) / 2, finite at angle 0.
    return jnp.concatenate([jnp.cos(angle / 2)[None], 0.5 * jnp.sinc(angle / (2 * jnp.pi)) * rot_3])


def limit_turn(from_4: jax.Array, to_4: jax.Array, max_angle: float) -> jax.Array:
    """The unit quaternion (w >= 0) from `from_4` towards `to_4`, turned at most `max_angle` rad.

    Normalized linear interpolation on the short arc: for the few degrees involved the angle it
    reaches is within 1e-4 of a slerp's (the angle is not linear in the blend weight only to
    third order). Both inputs are unit quaternions (w, x, y, z).
    """
    dot = jnp.sum(from_4 * to_4)
    to_4 = jnp.where(dot < 0, -to_4, to_4)  # q and -q are one rotation: take the short arc
    angle = 2.0 * jnp.arccos(jnp.clip(jnp.abs(dot), 0.0, 1.0))
    t = jnp.minimum(1.0, max_angle / jnp.maximum(angle, 1e-9))
    q = (1.0 - t) * from_4 + t * to_4
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def mat_to_quat(mat_3x3: jax.Array) -> jax.Array:
    """Rotation matrix -> unit quaternion (w, x, y, z), branch-free (Shepperd's method via masks)."""
    m = mat_3x3
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cands = jnp.stack(
        [
            jnp.array([1.0 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
            jnp.array(
                [
                    m[2, 1] - m[1, 2],
                    1.0 + m[0, 0] - m[1, 1] - m[2, 2],
                    m[0, 1] + m[1, 0],
                    m[0, 2] + m[2, 0],
                ]
            ),
            jnp.array(
                [
                    m[0, 2] - m[2, 0],
                    m[0, 1] + m[1, 0],
                    1.0 - m[0, 0] + m[1, 1] - m[2, 2],
                    m[1, 2] + m[2, 1],
                ]
            ),
            jnp.array(
                [
                    m[1, 0] - m[0, 1],
                    m[0, 2] + m[2, 0],
                    m[1, 2] + m[2, 1],
                    1.0 - m[0, 0] - m[1, 1] + m[2, 2],
                ]
            ),
        ]
    )
    best = jnp.argmax(jnp.array([tr, m[0, 0], m[1, 1], m[2, 2]]))
    q = cands[best]
    return q / jnp.linalg.norm(q)


def rotation_angle_deg(q_pred_Bx4: jax.Array, q_Bx4: jax.Array) -> jax.Array:
    """Sign-invariant rotation angle between unit quaternions, degrees.

    For unit q, p with relative rotation angle a: |p - q| = 2 sin(a / 4) for the nearer sign,
    so a = 4 asin(min(|p - q|, |p + q|) / 2), accurate at small angles (acos(|<p, q>|) is not
    in float32).
    """
    d = jnp.minimum(
        jnp.linalg.norm(q_pred_Bx4 - q_Bx4, axis=-1), jnp.linalg.norm(q_pred_Bx4 + q_Bx4, axis=-1)
    )
    return jnp.degrees(4.0 * jnp.arcsin(jnp.clip(d / 2.0, 0.0, 1.0)))
