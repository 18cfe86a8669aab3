"""Inverse kinematics with mink: from a target pen pose to joint targets for our xArm7.

A `FrameTask` on the `pen_tip` site pulls the tip to the target pose, a `PostureTask`
towards the home configuration resolves the arm's seventh degree of freedom (and keeps the
elbow where it writes comfortably), and a `ConfigurationLimit` keeps every joint inside its
range. Each solve warm-starts from the previous joint target, so at the control rate the
target moves a few millimetres and `iterations` Gauss-Newton-like steps of mink's QP
converge to well under 0.1 mm.

mink is NumPy on the host. `IKSolver.solve_batch` solves one control step for every seed
of a batched rollout in one host call; `calligrax.world.engine` calls it through `jax.pure_callback`.
"""

from __future__ import annotations

import dataclasses

import mink
import mujoco
import numpy as np

from calligrax.world import scene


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
      solver: the qpsolvers backend.
    """

    position_cost: float = 1.0
    orientation_cost: float = 0.3
    posture_cost: float = 1e-3
    damping: float = 1e-4
    iterations: int = 3
    dt: float = 0.05
    solver: str = "daqp"


class IKSolver:
    """Pen pose -> joint targets for one model; reusable across solves and seeds.

    Args:
      model: the scene's MjModel (7 arm joints, nq == 7).
      cfg: task weights and solver settings.
    """

    def __init__(self, model: mujoco.MjModel, cfg: IKConfig = IKConfig()):
        if model.nq != len(scene.ARM_JOINTS):
            raise ValueError(f"IKSolver expects the 7-joint arm scene, got nq={model.nq}")
        self.cfg = cfg
        self.model = model
        self.configuration = mink.Configuration(model)
        self.tip_task = mink.FrameTask(
            frame_name=scene.PEN_TIP_SITE,
            frame_type="site",
            position_cost=cfg.position_cost,
            orientation_cost=cfg.orientation_cost,
            lm_damping=1e-6,
        )
        self.posture_task = mink.PostureTask(model, cost=cfg.posture_cost)
        self.posture_task.set_target(np.asarray(scene.HOME_QPOS, np.float64))
        self.tasks = [self.tip_task, self.posture_task]
        self.limits = [mink.ConfigurationLimit(model)]

    def solve(self, q_7: np.ndarray, pose_7: np.ndarray) -> np.ndarray:
        """Joint targets (7,) that put the pen at `pose_7`, starting from `q_7`.

        Args:
          q_7: starting joint configuration, rad (the previous target, for warm start).
          pose_7: target pen pose: tip xyz (m, world) + quaternion wxyz.

        Returns:
          Joint targets, rad, float64 (7,).
        """
        cfg = self.cfg
        self.configuration.update(np.asarray(q_7, np.float64))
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
        return self.configuration.q.copy()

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
        self.configuration.update(np.asarray(q_7, np.float64))
        T = self.configuration.get_transform_frame_to_world(scene.PEN_TIP_SITE, "site")
        pos_err = float(np.linalg.norm(T.translation() - pose_7[:3]))
        q_have = T.rotation().wxyz
        dot = abs(float(np.dot(q_have, pose_7[3:] / np.linalg.norm(pose_7[3:]))))
        return pos_err, float(2 * np.arccos(min(1.0, dot)))
