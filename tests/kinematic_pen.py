"""A kinematic pen and one straight stroke, for the feedback expert's tests (`task.feedback`,
`task.dart`): the pen moves a share of the way to its command each step, stopped by the paper."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.task import feedback
from calligrax.task import press as task_press

LAG = 0.6
"""The kinematic pen moves this share of the way to its command each step (a servo's lag)."""


class Obs:
    """The fields of `world.engine.Observation` the feedback planner reads."""

    def __init__(self, pose_7, compression, step):
        self.pose_7, self.compression, self.step = pose_7, compression, step


def straight_plan(T: int = 80):
    """A 12 cm stroke along x: 30 steps in the air, T - 40 pressed (3 mm a step for T = 80),
    10 in the air; the reference tips are the lagged pen's."""
    n = T - 40
    x = np.concatenate([np.zeros(30), 0.12 / n * np.arange(n), np.full(10, 0.12 / n * (n - 1))])
    pose = np.zeros((T, 7), np.float32)
    pose[:, 0], pose[:, 1], pose[:, 3] = x, 0.01, 1.0
    pose[:, 2] = np.where((np.arange(T) >= 30) & (np.arange(T) < T - 10), 0.0, 0.01)
    down = (np.arange(T) >= 30) & (np.arange(T) < T - 10)
    tip = np.zeros((T, 3), np.float32)
    tip[0] = pose[0, :3]
    cfg = task_press.PressConfig()
    for k in range(1, T):  # the plan replayed in this world, its height pressed by feel
        z = task_press.press_height(
            pose[k, 2], down[k], np.concatenate([tip[k - 1], pose[k, 3:]]),
            compression(tip[k - 1]), PRESS, cfg,
        )  # fmt: skip
        cmd = np.array([pose[k, 0], pose[k, 1], z], np.float32)
        tip[k] = move(tip[k - 1], cmd)
    return feedback.Reference(
        pose_Tx7=jnp.asarray(pose), down_T=jnp.asarray(down), tip_Tx3=jnp.asarray(tip),
        quat_Tx4=jnp.asarray(pose[:, 3:]), press=jnp.float32(PRESS), last=jnp.int32(T - 1),
    )  # fmt: skip


PRESS = 0.0015
"""The compression the kinematic pen reads while it is on the paper (z = 0), m."""


def compression(tip_3):
    return jnp.where(tip_3[2] <= 1e-9, jnp.float32(PRESS), jnp.float32(0.0))


def move(tip_3, command_3):
    """The lagged pen one step on towards its command, stopped by the paper at z = 0."""
    return jnp.asarray(tip_3 + LAG * (command_3 - tip_3)).at[2].max(0.0)


@functools.partial(jax.jit, static_argnames=("planner", "extra"))
def kinematic_rollout(planner, ref, start_tip_3, kick_step, kick_xy, state, extra=0):
    """Runs `planner` (`feedback.planner`, `dart.planner`) from `state` on the lagged pen for
    the plan's length (plus `extra` steps); at `kick_step` the pen is pushed by `kick_xy`.
    Returns (tips_Tx3, labels, sent_Tx7)."""
    T = ref.pose_Tx7.shape[0]

    def step(carry, k):
        tip, state = carry
        tip = tip.at[:2].add(jnp.where(k == kick_step, kick_xy, 0.0))
        obs = Obs(jnp.concatenate([tip, ref.pose_Tx7[0, 3:]]), compression(tip), k)
        sent, state = planner(state, obs)
        return (move(tip, sent[:3]), state), (tip, state.trace, sent)

    _, (tips, labels, sent) = jax.lax.scan(step, (start_tip_3, state), jnp.arange(T - 1 + extra))
    return tips, labels, sent


def return_xy(ref, tips, labels):
    """Per step, the label's x-y less the pen's plus the plan's own step from its phase (none
    while the phase waits for the pen at a press that is due)."""
    phase = np.asarray(labels.phase)
    k = np.minimum(phase + 1, int(ref.last))
    lead = np.asarray(ref.pose_Tx7)[k, :2] - np.asarray(ref.tip_Tx3)[phase, :2]
    waits = np.asarray(ref.down_T)[k] & ~np.asarray(labels.down)
    lead[waits] = 0.0
    return np.asarray(labels.pose_7)[:, :2] - np.asarray(tips)[:, :2] - lead
