"""The batched rollout engine: MJX physics, mink IK, ink and camera images across seeds.

One call of `Engine.rollout` runs B seeds for T control steps inside one jit-compiled
`lax.scan`. Each control step, for every seed at once:

1. the planner (a pure function, vmapped over seeds) sees the last camera image and the
   measured pen pose and returns the next target pen pose;
2. mink IK turns every target into joint targets in one host call (`jax.pure_callback`),
   warm-started from the previous targets; the seed's tracking noise is added;
3. the arm tracks them over `substeps` MJX physics steps with the joint servo of
   `calligrax.servo` (the same control law as the C MuJoCo cell);
4. the brush of `calligrax.ink` inks the canvas from the tip positions every `ink_every`
   substeps;
5. the camera image is ray-cast from the new state with the seed's lighting
   (`calligrax.render`), and the measured pen pose is read off the `pen_tip` site.

Seeds differ by their `calligrax.perturb.Perturbation`: lighting (render only), and pose
(initial joints, paper position, camera pose, joint tracking noise).

The planner interface::

    planner(state, obs: Observation) -> (target_pose_7, state)

is written for one seed; the engine vmaps it. `expert_planner` replays precomputed plans.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from calligrax import ik, ink, perturb, render, scene, servo


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of a batched rollout.

    Attributes:
      control_hz: control rate, Hz.
      substeps: physics steps per control step.
      ink_every: substeps between ink samples.
      record_images: keep every camera frame in the output (B x T x H x W x 3 uint8);
        off for large batches where only the final canvases matter.
      ink: canvas and brush.
      ik: mink settings.
      render: camera image settings.
    """

    control_hz: float = 20.0
    substeps: int = 25
    ink_every: int = 5
    record_images: bool = True
    ink: ink.InkConfig = ink.InkConfig()
    ik: ik.IKConfig = ik.IKConfig()
    render: render.RenderConfig = render.RenderConfig()

    def __post_init__(self):
        if self.substeps % self.ink_every:
            raise ValueError(f"ink_every={self.ink_every} must divide substeps={self.substeps}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observation:
    """What a planner sees at control step `step` (one seed; the engine adds a batch axis).

    Attributes:
      image_HxWx3: the camera image, uint8 RGB.
      pose_7: measured pen pose: tip xyz (m, world) + quaternion wxyz (w >= 0).
      step: control step index, int32.
    """

    image_HxWx3: jax.Array
    pose_7: jax.Array
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class Rollout:
    """The outputs of a batched rollout, as NumPy arrays (index 0 is the initial state).

    Attributes:
      pose_BxTx7: measured pen pose per control step.
      qpos_BxTx7: joint positions, rad.
      target_BxTx7: planner targets (row 0: the initial pose).
      image_BxTxHxWx3: camera images, uint8 (None unless `record_images`).
      canvas_BxHxW: the final ink canvases, float32 in [0, 1].
      seconds: wall time of the call, s (including compilation on a first call).
      ik_seconds: host time spent in IK, s.
    """

    pose_BxTx7: np.ndarray
    qpos_BxTx7: np.ndarray
    target_BxTx7: np.ndarray
    image_BxTxHxWx3: np.ndarray | None
    canvas_BxHxW: np.ndarray
    seconds: float
    ik_seconds: float


def pen_pose(data: mjx.Data, tip_site: int) -> jax.Array:
    """The pen pose (7,) of one MJX data: tip position + site quaternion with w >= 0."""
    quat = _mat_to_quat(data.site_xmat[tip_site])
    quat = jnp.where(quat[0] < 0, -quat, quat)
    return jnp.concatenate([data.site_xpos[tip_site], quat])


def _mat_to_quat(mat_3x3: jax.Array) -> jax.Array:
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


Planner = Callable[[Any, Observation], tuple[jax.Array, Any]]


def expert_planner(state: dict, obs: Observation) -> tuple[jax.Array, dict]:
    """Replays a plan: `state["plan_Tx7"]`, returns the pose for step + 1 (held at the end)."""
    plan = state["plan_Tx7"]
    k = jnp.minimum(obs.step + 1, plan.shape[0] - 1)
    return plan[k], state


def pad_plans(plans_Tx7: list[np.ndarray]) -> np.ndarray:
    """Stacks plans of different lengths into (B, T_max, 7), holding each last pose."""
    t_max = max(len(p) for p in plans_Tx7)
    out = np.empty((len(plans_Tx7), t_max, 7), np.float32)
    for b, p in enumerate(plans_Tx7):
        out[b, : len(p)] = p
        out[b, len(p) :] = p[-1]
    return out


class Engine:
    """Batched rollouts of one scene; compiled functions are cached per planner and length.

    Args:
      model: the scene MjModel (`calligrax.scene.load_model()`).
      cfg: rollout settings.
    """

    def __init__(self, model: mujoco.MjModel, cfg: RolloutConfig = RolloutConfig()):
        dt_control = 1.0 / cfg.control_hz
        if abs(cfg.substeps * model.opt.timestep - dt_control) > 1e-9:
            raise ValueError(
                f"{cfg.substeps} substeps of {model.opt.timestep} s do not make a {dt_control} s step"
            )
        self.cfg = cfg
        self.model = model
        self.ids = scene.scene_ids(model)
        self.mjx_model = mjx.put_model(model)
        self.ik_solver = ik.IKSolver(model, cfg.ik)
        self.lag_7 = jnp.asarray(servo.lag_seconds(model), jnp.float32)
        self.nominal_lighting = render.nominal_lighting(model)
        self.home_qpos = np.asarray(scene.HOME_QPOS, np.float32)
        self._ik_seconds = 0.0
        self._compiled: dict = {}

    def perturbations(
        self, seeds, lighting_scale: float, pose_scale: float
    ) -> perturb.Perturbation:
        """Batched perturbations for integer `seeds` at the given scales."""
        return perturb.sample_batch(
            np.asarray(seeds), lighting_scale, pose_scale, self.nominal_lighting
        )

    def _ik_host(self, q_Bx7, pose_Bx7):
        t0 = time.perf_counter()
        out = self.ik_solver.solve_batch(np.asarray(q_Bx7), np.asarray(pose_Bx7)).astype(np.float32)
        self._ik_seconds += time.perf_counter() - t0
        return out

    def _build(self, planner: Planner, num_steps: int):
        cfg = self.cfg
        ids = self.ids
        m0 = self.mjx_model
        dt_control = 1.0 / cfg.control_hz
        cam = ids.camera

        def physics(m, d, q_prev_7, q_next_7):
            ctrl_Sx7 = servo.substep_ctrl(
                q_prev_7, q_next_7, self.lag_7, cfg.substeps, dt_control, xp=jnp
            )

            def sub(d, ctrl_7):
                d = mjx.step(m, d.replace(ctrl=ctrl_7))
                return d, d.site_xpos[ids.tip_site]

            with jax.named_scope("physics"):
                d, tips_Sx3 = jax.lax.scan(sub, d, ctrl_Sx7)
            return d, tips_Sx3[cfg.ink_every - 1 :: cfg.ink_every]

        def paper_frame(d):
            return d.xpos[ids.paper_body], d.xmat[ids.paper_body]

        def observe(m, d, canvas, lighting, step):
            with jax.named_scope("render"):
                image = render.render(m, d, canvas, lighting, cam, ids, cfg.render)
            return Observation(image_HxWx3=image, pose_7=pen_pose(d, ids.tip_site), step=step)

        def run(pert: perturb.Perturbation, planner_state):
            m_B = jax.vmap(lambda p: perturb.apply_to_model(m0, p, ids))(pert)
            q0_Bx7 = jax.vmap(lambda p: perturb.initial_qpos(jnp.asarray(self.home_qpos), p))(pert)

            def init_data(m, q0):
                d = mjx.make_data(m)
                d = d.replace(qpos=q0, ctrl=q0)
                return mjx.forward(m, d)

            d_B = jax.vmap(init_data)(m_B, q0_Bx7)
            canvas_B = jnp.zeros((q0_Bx7.shape[0], cfg.ink.size, cfg.ink.size), jnp.float32)
            step0 = jnp.zeros(q0_Bx7.shape[0], jnp.int32)
            obs_B = jax.vmap(observe)(m_B, d_B, canvas_B, pert.lighting, step0)

            def control_step(carry, k):
                d_B, qcmd_Bx7, qsent_prev_Bx7, canvas_B, pstate_B, obs_B = carry
                target_Bx7, pstate_B = jax.vmap(planner)(pstate_B, obs_B)
                with jax.named_scope("ik"):
                    qnext_Bx7 = jax.pure_callback(
                        self._ik_host,
                        jax.ShapeDtypeStruct(qcmd_Bx7.shape, jnp.float32),
                        qcmd_Bx7,
                        target_Bx7.astype(jnp.float32),
                        vmap_method="broadcast_all",
                    )
                noise_Bx7 = jax.vmap(
                    lambda p: (
                        p.tracking_noise_std
                        * jax.random.normal(jax.random.fold_in(p.noise_key, k), (7,))
                    )
                )(pert)
                qsent_Bx7 = qnext_Bx7 + noise_Bx7
                d_B, tips_BxNx3 = jax.vmap(physics)(m_B, d_B, qsent_prev_Bx7, qsent_Bx7)

                def inks(canvas, d_prev_tip, tips, d):
                    pos, mat = paper_frame(d)
                    pts = jnp.concatenate([d_prev_tip[None], tips], axis=0)
                    return ink.deposit_path(canvas, ink.world_to_paper(pts, pos, mat), cfg.ink)

                with jax.named_scope("ink"):
                    canvas_B = jax.vmap(inks)(canvas_B, obs_B.pose_7[:, :3], tips_BxNx3, d_B)
                obs_B = jax.vmap(observe)(m_B, d_B, canvas_B, pert.lighting, obs_B.step + 1)
                out = dict(pose=obs_B.pose_7, qpos=d_B.qpos, target=target_Bx7)
                if cfg.record_images:
                    out["image"] = obs_B.image_HxWx3
                return (d_B, qnext_Bx7, qsent_Bx7, canvas_B, pstate_B, obs_B), out

            carry0 = (d_B, q0_Bx7, q0_Bx7, canvas_B, planner_state, obs_B)
            carry, outs = jax.lax.scan(control_step, carry0, jnp.arange(num_steps - 1))
            first = dict(pose=obs_B.pose_7, qpos=d_B.qpos, target=obs_B.pose_7)
            if cfg.record_images:
                first["image"] = obs_B.image_HxWx3
            traj = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), first, outs)
            traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)  # (T, B, ...) -> (B, T, ...)
            return traj, carry[3]

        return jax.jit(run)

    def rollout(
        self,
        planner: Planner,
        planner_state: Any,
        pert: perturb.Perturbation,
        num_steps: int,
    ) -> Rollout:
        """Runs `num_steps` control steps (including the initial state) for every seed.

        Args:
          planner: the per-seed planner (see the module docstring).
          planner_state: its batched initial state (leading axis B).
          pert: batched perturbations (leading axis B), e.g. from `perturbations`.
          num_steps: T, the number of control steps recorded (T - 1 are executed).

        Returns:
          A `Rollout` of NumPy arrays.
        """
        key = (planner, int(num_steps))
        if key not in self._compiled:
            self._compiled[key] = self._build(planner, int(num_steps))
        self._ik_seconds = 0.0
        t0 = time.perf_counter()
        traj, canvas = jax.block_until_ready(self._compiled[key](pert, planner_state))
        seconds = time.perf_counter() - t0
        return Rollout(
            pose_BxTx7=np.asarray(traj["pose"]),
            qpos_BxTx7=np.asarray(traj["qpos"]),
            target_BxTx7=np.asarray(traj["target"]),
            image_BxTxHxWx3=np.asarray(traj["image"]) if "image" in traj else None,
            canvas_BxHxW=np.asarray(canvas),
            seconds=seconds,
            ik_seconds=self._ik_seconds,
        )
