"""The joint servo between control steps, shared by the C MuJoCo cell and the MJX rollout.

At each control step IK gives new joint targets q_next; over the physics substeps the
actuator setpoint moves linearly from the previous targets q_prev to q_next. The actuators
are PD servos, force = kp (ctrl - q) - kv qdot, which lag a moving setpoint by kv/kp times
its velocity (0.1 s here: 5 mm at 50 mm/s). Feeding the setpoint's velocity forward,
ctrl = q_ref + (kv/kp) qdot_ref, cancels that lag, so the arm tracks the plan in time.
Written with array operators only, so it runs on NumPy arrays and on traced jax arrays.
"""

from __future__ import annotations

import mujoco
import numpy as np


def lag_seconds(model: mujoco.MjModel) -> np.ndarray:
    """kv/kp per actuator, s (7,): the lag of each PD servo behind a moving setpoint."""
    kp = model.actuator_gainprm[:, 0]
    kv = -model.actuator_biasprm[:, 2]
    return (kv / kp).astype(np.float64)


def substep_ctrl(q_prev_7, q_next_7, lag_7, n_substeps: int, dt_control: float, xp=np):
    """Actuator setpoints for each substep of one control step.

    Args:
      q_prev_7: joint targets at the start of the control step, rad.
      q_next_7: joint targets at its end, rad.
      lag_7: kv/kp per actuator, s.
      n_substeps: physics steps per control step.
      dt_control: control period, s.
      xp: the array module (numpy or jax.numpy).

    Returns:
      (n_substeps, 7) setpoints: substep k ends at fraction (k + 1)/n_substeps of the way.
    """
    alpha_S = (xp.arange(n_substeps) + 1.0) / n_substeps
    q_ref = q_prev_7 + alpha_S[:, None] * (q_next_7 - q_prev_7)
    qdot_ref = (q_next_7 - q_prev_7) / dt_control
    return q_ref + lag_7 * qdot_ref
