"""The writing cell in C MuJoCo: the expert's plan executed on the simulated arm, with ink.

This is the reference execution: one arm, plain `mujoco.mj_step`, mink IK each control
step, the shared joint servo of `calligrax.world.servo`, and the pure-JAX brush of
`calligrax.world.ink` fed with the tip positions and the compression every `ink_every` physics
substeps. The plan's presses are pressed by feel (`calligrax.task.press`): the commanded
height follows the compression the pen's holder measures. The batched
MJX engine (`calligrax.world.engine`) runs the same control law and is checked against this.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from calligrax.task import expert, glyphs
from calligrax.task import press as task_press
from calligrax.world import ik as world_ik
from calligrax.world import ink as world_ink
from calligrax.world import scene, servo


@dataclasses.dataclass(frozen=True)
class CellConfig:
    """How the plan is executed.

    Attributes:
      substeps: physics steps per control step (timestep 2 ms -> 25 at 20 Hz).
      ink_every: substeps between ink samples (5 -> the brush sees 5 segments per step).
      ink: canvas and brush.
      ik: mink settings.
    """

    substeps: int = 25
    ink_every: int = 5
    ink: world_ink.InkConfig = world_ink.InkConfig()
    ik: world_ik.IKConfig = world_ik.IKConfig()

    def __post_init__(self):
        if self.substeps % self.ink_every:
            raise ValueError(f"ink_every={self.ink_every} must divide substeps={self.substeps}")


@dataclasses.dataclass(frozen=True)
class Execution:
    """What happened when a plan ran (index 0 is the initial state; T = plan steps).

    Attributes:
      plan: the plan that ran.
      pose_Tx7: measured pen pose at each control step (tip xyz m + quat wxyz).
      qpos_Tx7: measured joint positions, rad.
      qcmd_Tx7: IK joint targets, rad.
      command_Tx7: the commanded pen pose (the plan's, with the height pressed by feel).
      compression_T: the pen's measured compression in its holder, m.
      depth_T: height of the paper surface above the tip (`pen_nib`), m (negative above).
      canvas_HxW: the ink canvas at the end, float32 in [0, 1].
      ik_seconds: total time spent in IK, s.
      seconds: total wall time, s.
    """

    plan: expert.Plan
    pose_Tx7: np.ndarray
    qpos_Tx7: np.ndarray
    qcmd_Tx7: np.ndarray
    command_Tx7: np.ndarray
    compression_T: np.ndarray
    depth_T: np.ndarray
    canvas_HxW: np.ndarray
    ik_seconds: float
    seconds: float

    def tracking_error_m(self) -> np.ndarray:
        """Distance between commanded and measured tip per control step, m (T,)."""
        return np.linalg.norm(self.pose_Tx7[:, :3] - self.command_Tx7[:, :3], axis=1)

    def writing_error_m(self) -> np.ndarray:
        """In-plane (x, y) tip error while the pen is commanded down, m."""
        d = self.pose_Tx7[:, :2] - self.plan.pose_Tx7[:, :2]
        return np.linalg.norm(d[self.plan.pen_down_T], axis=1)


def home_tip(model: mujoco.MjModel) -> np.ndarray:
    """World position of the pen tip at the `home` keyframe, m (3,)."""
    data = mujoco.MjData(model)
    scene.reset_home(model, data)
    return scene.pen_pose(model, data)[:3].copy()


def paper_z(model: mujoco.MjModel) -> float:
    """World height of the paper's top surface (the `paper` body origin), m."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return float(data.xpos[scene.scene_ids(model).paper_body][2])


def execute(model: mujoco.MjModel, plan: expert.Plan, cfg: CellConfig = CellConfig()) -> Execution:
    """Runs `plan` on the arm from the home keyframe.

    Args:
      model: the scene.
      plan: the expert's (or anyone's) pose series; its control rate must match
        `cfg.substeps * model.opt.timestep`.
      cfg: execution settings.

    Returns:
      The measured `Execution`.
    """
    t_start = time.perf_counter()
    dt_control = 1.0 / plan.control_hz
    if abs(cfg.substeps * model.opt.timestep - dt_control) > 1e-9:
        raise ValueError(
            f"{cfg.substeps} substeps of {model.opt.timestep} s do not make a {dt_control} s control step"
        )
    ids = scene.scene_ids(model)
    data = mujoco.MjData(model)
    scene.reset_home(model, data)
    solver = world_ik.IKSolver(model, cfg.ik)
    lag = servo.lag_seconds(model)
    paper_pos = data.xpos[ids.paper_body].copy()
    paper_mat = data.xmat[ids.paper_body].reshape(3, 3).copy()
    deposit = jax.jit(world_ink.deposit_samples, static_argnames="cfg")
    canvas = world_ink.blank_canvas(cfg.ink)

    T = plan.num_steps
    pose = np.zeros((T, 7))
    qpos = np.zeros((T, 7))
    qcmd = np.zeros((T, 7))
    command = plan.pose_Tx7.copy()

    def brush_sample() -> np.ndarray:
        """`engine.brush_sample` of the C data: the `pen_nib` position and the compression."""
        return np.array([*data.site_xpos[ids.nib_site], data.qpos[ids.slide_qpos_adr]])

    samples = np.zeros((T, 4))  # per control step
    pose[0] = scene.pen_pose(model, data)
    qpos[0] = data.qpos[list(ids.qpos_adr)]
    qcmd[0] = data.ctrl.copy()
    samples[0] = brush_sample()
    press_cfg = task_press.PressConfig()
    n_ink = cfg.substeps // cfg.ink_every
    ik_seconds = 0.0
    for k in range(T - 1):
        command[k + 1, 2] = float(
            task_press.press_height(
                plan.pose_Tx7[k + 1, 2], plan.pen_down_T[k + 1], pose[k], samples[k, 3],
                plan.style.press_depth, press_cfg,
            )
        )  # fmt: skip
        t0 = time.perf_counter()
        qcmd[k + 1] = solver.solve(qcmd[k], command[k + 1])
        ik_seconds += time.perf_counter() - t0
        ctrl_Sx7 = servo.substep_ctrl(qcmd[k], qcmd[k + 1], lag, cfg.substeps, dt_control)
        nibs = np.zeros((n_ink + 1, 4))
        nibs[0] = samples[k]
        for s in range(cfg.substeps):
            data.ctrl[:] = ctrl_Sx7[s]
            mujoco.mj_step(model, data)
            if (s + 1) % cfg.ink_every == 0:
                nibs[(s + 1) // cfg.ink_every] = brush_sample()
        if (nibs[:, 3] > world_ink.TOUCH).any():  # skip the device call while the pen is up
            canvas = deposit(
                canvas, jnp.asarray(nibs, jnp.float32), paper_pos, paper_mat, cfg=cfg.ink
            )
        pose[k + 1] = scene.pen_pose(model, data)
        qpos[k + 1] = data.qpos[list(ids.qpos_adr)]
        samples[k + 1] = nibs[-1]  # the last substep's: this control step's state
    return Execution(
        plan=plan,
        pose_Tx7=pose,
        qpos_Tx7=qpos,
        qcmd_Tx7=qcmd,
        command_Tx7=command,
        compression_T=samples[:, 3],
        depth_T=paper_pos[2] - samples[:, 2],
        canvas_HxW=np.asarray(canvas),
        ik_seconds=ik_seconds,
        seconds=time.perf_counter() - t_start,
    )


def plot_xy(execution: Execution, box: glyphs.WritingBox, size_px: int = 400) -> np.ndarray:
    """An x-y plot (as the character reads) of commanded (blue) and measured (red) tip paths."""
    img = np.full((size_px, size_px, 3), 255, np.uint8)

    def to_px(xy):
        uv = box.from_world(xy) / 109.0 * size_px
        return np.round(uv).astype(np.int32)

    plan = execution.plan
    for pts, down, colour in (
        (plan.pose_Tx7[:, :2], plan.pen_down_T, (255, 120, 0)),
        (execution.pose_Tx7[:, :2], execution.depth_T > 0, (0, 0, 220)),
    ):
        for stroke in np.split(np.arange(len(pts)), np.nonzero(np.diff(down.astype(int)))[0] + 1):
            if down[stroke[0]] and len(stroke) > 1:
                cv2.polylines(img, [to_px(pts[stroke])], False, colour, 1, cv2.LINE_AA)
    return img
