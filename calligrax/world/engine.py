"""The batched rollout engine: MJX physics, mink IK, ink and camera images across seeds.

One call of `Engine.rollout` runs B seeds for T control steps inside one jit-compiled
`lax.scan`. Each control step, for every seed at once:

1. the planner (a pure function, vmapped over seeds) sees the last camera image, the
   measured pen pose and the pen's compression in its sprung holder, and returns the next
   target pen pose;
2. IK turns every target into joint targets, warm-started from the previous targets: mink's
   QP solved in the graph (`calligrax.world.ik.graph_solve`, the default), or mink itself in
   one host call per control step (`jax.pure_callback`, `RolloutConfig.ik_backend="mink"`);
   the seed's tracking noise is added;
3. the arm tracks them over `substeps` MJX physics steps with the joint servo of
   `calligrax.world.servo` (the same control law as the C MuJoCo cell);
4. the brush of `calligrax.world.ink` inks the canvas from the tip (`pen_nib`) positions and
   the compression every `ink_every` substeps;
5. the camera image is ray-cast from the new state with the seed's lighting
   (`calligrax.world.static_image.render_moving`: the static scene's part, traced once per episode,
   and the moving arm and pen where they may be seen), the measured pen pose is read off
   the `pen_tip` site and the compression off the `pen_slide` joint.

With several local devices (GPUs, or CPU devices under
`XLA_FLAGS=--xla_force_host_platform_device_count=N`; not calligrax's own two of the CPU,
`devices.rollout_mesh`) the seed axis is sharded across all of them (`jax.sharding`, a one-axis mesh "seeds"); the batch is padded with copies of its last seed
to a multiple of the device count and the copies are cut from the outputs. Every seed's
arithmetic is its own; XLA's float round-off varies with the batch shape per device
(docs/decisions.md#seed-sharding).

Seeds differ by their `calligrax.world.perturb.Perturbation`: lighting (render only), and pose
(initial joints, paper position, camera pose, joint tracking noise).

The planner interface::

    planner(state, obs: Observation) -> (target_pose_7, state)

is written for one seed; the engine vmaps it. A planner that is a `jax.tree_util.Partial` has
its arguments (a policy's parameters, say) traced as inputs of the compiled step, so planners
that share the function share one compilation (docs/decisions.md#planner-arguments); any other
callable is compiled once per object. `expert_planner` replays precomputed plans,
pressing by feel (`calligrax.task.press`). A planner state with a `trace` attribute (a pytree)
has it recorded every step (`Rollout.trace`): what a planner decided besides its target, such
as the expert's label of a state it did not command (`calligrax.task.feedback`).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from calligrax import devices, geometry
from calligrax.errors import ConfigError
from calligrax.task import press as task_press
from calligrax.world import cell as world_cell
from calligrax.world import ik as world_ik
from calligrax.world import ink as world_ink
from calligrax.world import perturb, scene, servo, static_image
from calligrax.world import render as world_render


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of a batched rollout.

    Attributes:
      control_hz: control rate, Hz.
      substeps: physics steps per control step.
      ink_every: substeps between ink samples.
      chunk: control steps per jitted `lax.scan` call (one compilation serves any length).
      record_images: keep every camera frame in the output (B x T x H x W x 3 uint8);
        off for large batches where only the final canvases matter.
      ink: canvas and brush.
      ik: IK task weights and solver settings.
      ik_backend: "graph" (mink's QP solved in the jitted rollout) or "mink" (mink on the host,
        the reference, one callback per control step).
      render: camera image settings.
    """

    control_hz: float = 20.0
    substeps: int = 25
    ink_every: int = 5
    chunk: int = 50
    record_images: bool = True
    ink: world_ink.InkConfig = world_ink.InkConfig()
    ik: world_ik.IKConfig = world_ik.IKConfig()
    ik_backend: str = "graph"
    # No shadows: the arm's shadow would hide the ink the policy must see, at 2x the cost.
    render: world_render.RenderConfig = world_render.RenderConfig(shadows=False)

    def __post_init__(self):
        if self.ik_backend not in world_ik.BACKENDS:
            raise ConfigError(
                f"RolloutConfig.ik_backend={self.ik_backend!r}: choose one of {world_ik.BACKENDS}"
            )
        if self.substeps % self.ink_every:
            raise ValueError(f"ink_every={self.ink_every} must divide substeps={self.substeps}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observation:
    """What a planner sees at control step `step` (one seed; the engine adds a batch axis).

    Attributes:
      image_HxWx3: the camera image, uint8 RGB.
      pose_7: measured pen pose: tip xyz (m, world) + quaternion wxyz (w >= 0), of the
        `pen_tip` site (the tip with the holder's spring relaxed).
      compression: the pen's compression in its holder, m (>= 0; 0 = not touching).
      step: control step index, int32.
    """

    image_HxWx3: jax.Array
    pose_7: jax.Array
    compression: jax.Array
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class Rollout:
    """The outputs of a batched rollout, as NumPy arrays (index 0 is the initial state).

    Attributes:
      pose_BxTx7: measured pen pose per control step.
      qpos_BxTx7: arm joint positions, rad.
      compression_BxT: the pen's compression in its holder, m.
      target_BxTx7: planner targets (row 0: the initial pose).
      image_BxTxHxWx3: camera images, uint8 (None unless `record_images`).
      canvas_BxHxW: the final ink canvases, float32 in [0, 1].
      seconds: wall time of the call, s (including compilation on a first call).
      ik_seconds: host time spent in IK, s.
      trace: the planner state's `trace` per step, leaves (B, T, ...) (row 0: the initial
        state's; row k: after the planner's call at step k - 1, as `target_BxTx7`), or None.
    """

    pose_BxTx7: np.ndarray
    qpos_BxTx7: np.ndarray
    compression_BxT: np.ndarray
    target_BxTx7: np.ndarray
    image_BxTxHxWx3: np.ndarray | None
    canvas_BxHxW: np.ndarray
    seconds: float
    ik_seconds: float
    trace: Any = None


def physics_meta(model: mujoco.MjModel, cfg: RolloutConfig = RolloutConfig()) -> str:
    """What a recording's "physics" metadata holds: the scene's MuJoCo step and solver and the
    substeps of a control step (a recording of other physics is stale)."""
    return json.dumps(
        {
            "timestep": float(model.opt.timestep),
            "integrator": mujoco.mjtIntegrator(model.opt.integrator).name,
            "iterations": int(model.opt.iterations),
            "ls_iterations": int(model.opt.ls_iterations),
            "control_hz": cfg.control_hz,
            "substeps": cfg.substeps,
            "ink_every": cfg.ink_every,
        }
    )


def brush_sample(data: mjx.Data, ids: scene.SceneIds) -> jax.Array:
    """What the brush needs of one state, (4,): the `pen_nib` world position and the
    compression, m."""
    return jnp.append(data.site_xpos[ids.nib_site], data.qpos[ids.slide_qpos_adr])


def pen_pose(data: mjx.Data, tip_site: int) -> jax.Array:
    """The pen pose (7,) of one MJX data: tip position + site quaternion with w >= 0."""
    quat = geometry.mat_to_quat(data.site_xmat[tip_site])
    quat = jnp.where(quat[0] < 0, -quat, quat)
    return jnp.concatenate([data.site_xpos[tip_site], quat])


Planner = Callable[[Any, Observation], tuple[jax.Array, Any]]


def expert_planner(state: dict, obs: Observation) -> tuple[jax.Array, dict]:
    """Replays a plan, pressing by feel: the pose of `state["plan_Tx7"]` for step + 1 (held at
    the end), its height from `task.press.press_height` where `state["down_T"]` says press,
    with the target compression `state["press"]`."""
    plan = state["plan_Tx7"]
    k = jnp.minimum(obs.step + 1, plan.shape[0] - 1)
    z = task_press.press_height(
        plan[k, 2], state["down_T"][k], obs.pose_7, obs.compression, state["press"],
        task_press.PressConfig(),
    )  # fmt: skip
    return plan[k].at[2].set(z), state


def expert_state(plans: list, batch: int | None = None, length: int | None = None) -> dict:
    """The batched `expert_planner` state of `task.expert.Plan`s (padded to the longest, or to
    `length` steps where that is more: one state shape, so one compilation, for plans of any
    length; the first plan repeated to `batch` rows when given)."""
    plans = list(plans) * (batch if batch is not None else 1)
    return {
        "plan_Tx7": jnp.asarray(pad_plans([p.pose_Tx7 for p in plans], length)),
        "down_T": jnp.asarray(
            pad_plans([p.pen_down_T[:, None] for p in plans], length)[..., 0] > 0
        ),
        "press": jnp.asarray([p.style.press_depth for p in plans], jnp.float32),
    }


def pad_plans(plans_Tx7: list[np.ndarray], length: int | None = None) -> np.ndarray:
    """Stacks plans of different lengths into (B, T, D), T the longest (or `length`), holding
    each last row."""
    t_max = max(*(len(p) for p in plans_Tx7), length or 0)
    out = np.empty((len(plans_Tx7), t_max, plans_Tx7[0].shape[1]), np.float32)
    for b, p in enumerate(plans_Tx7):
        out[b, : len(p)] = p
        out[b, len(p) :] = p[-1]
    return out


class Engine:
    """Batched rollouts of one scene; compiled once per planner function and state shape.

    Args:
      model: the scene MjModel (`calligrax.world.scene.load_model()`).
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
        self.mjx_model = mjx.put_model(model, device=jax.local_devices()[0])  # (not devices()[0])
        self.ik_solver = world_ik.IKSolver(model, cfg.ik)
        self.lag_7 = jnp.asarray(servo.lag_seconds(model), jnp.float32)
        self.nominal_lighting = world_render.nominal_lighting(model)
        self.home_qpos = np.asarray(scene.HOME_QPOS, np.float32)
        self._ik_seconds = 0.0
        self._compiled = None  # (init, chunk), built at the first rollout
        self._build_lock = threading.Lock()  # rollouts may run in threads (`episodes.rollout`)

    def perturbations(
        self,
        seeds,
        lighting_scale: float,
        pose_scale: float,
        factors: tuple[str, ...] = perturb.FACTORS,
    ) -> perturb.Perturbation:
        """Batched perturbations for integer `seeds` at the given scales, of `factors` only."""
        return perturb.sample_batch(
            np.asarray(seeds), lighting_scale, pose_scale, self.nominal_lighting, tuple(factors)
        )

    def paper_places(self, pert: perturb.Perturbation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where each episode's sheet is: (paper_offset_Bx3, paper_xy_Bx2, paper_z_B), world m
        (the offset from the nominal sheet, its centre, its surface's height)."""
        nominal_xyz = np.asarray(self.model.body_pos[self.ids.paper_body], np.float64)
        offset_Bx3 = np.asarray(pert.paper_offset_3, np.float64)
        return (
            offset_Bx3,
            nominal_xyz[:2] + offset_Bx3[:, :2],
            world_cell.paper_z(self.model) + offset_Bx3[:, 2],
        )

    def _place(self, tree: Any, batch: int) -> Any:
        """`tree` (leading axis `batch`) padded and sharded by seed over the local devices."""
        by_seed = devices.batch_sharding(devices.rollout_mesh())
        if by_seed is None:
            return tree
        padded = -(-batch // by_seed.mesh.size) * by_seed.mesh.size

        def place(x):
            x = jnp.asarray(x)  # (typed PRNG keys stay jax arrays)
            if padded > batch:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], padded - batch, axis=0)])
            return jax.device_put(x, by_seed)

        return jax.tree.map(place, tree)

    def _ik_host(self, q_Bx7, pose_Bx7):
        t0 = time.perf_counter()
        out = self.ik_solver.solve_batch(np.asarray(q_Bx7), np.asarray(pose_Bx7)).astype(np.float32)
        self._ik_seconds += time.perf_counter() - t0
        return out

    def _build(self):
        """Jitted (init, chunk) functions; the chunk takes the planner (a `Partial`, its
        arguments traced) and runs `cfg.chunk` steps."""
        cfg = self.cfg
        ids = self.ids
        m0 = self.mjx_model
        dt_control = 1.0 / cfg.control_hz
        cam = ids.camera
        lag_7 = self.lag_7
        home_7 = jnp.asarray(self.home_qpos)

        def physics(m, d, q_prev_7, q_next_7):
            ctrl_Sx7 = servo.substep_ctrl(
                q_prev_7, q_next_7, lag_7, cfg.substeps, dt_control, xp=jnp
            )

            def sub(d, ctrl_7):
                d = mjx.step(m, d.replace(ctrl=ctrl_7))
                return d, brush_sample(d, ids)

            d, nibs_Sx4 = jax.lax.scan(sub, d, ctrl_Sx7)
            return d, nibs_Sx4[cfg.ink_every - 1 :: cfg.ink_every]

        def observe(m, d, canvas, lighting, static, step):
            image = static_image.render_moving(m, d, canvas, lighting, static, cam, ids, cfg.render)
            return Observation(
                image_HxWx3=image,
                pose_7=pen_pose(d, ids.tip_site),
                compression=d.qpos[ids.slide_qpos_adr],
                step=step,
            )

        def prepare(m, d, lighting):
            return static_image.prepare_static(m, d, lighting, cam, ids, cfg.render)

        # Only the perturbed fields (paper, table, camera) carry a seed axis; the rest is shared.
        m_axes = perturb.model_axes(m0)

        def solve_ik(q_Bx7, target_Bx7):
            if cfg.ik_backend == "mink":
                return jax.pure_callback(
                    self._ik_host,
                    jax.ShapeDtypeStruct(q_Bx7.shape, jnp.float32),
                    q_Bx7,
                    target_Bx7,
                    vmap_method="broadcast_all",
                )
            # The arm's kinematics are not perturbed: one model serves every seed.
            return jax.vmap(
                lambda q, t: world_ik.graph_solve(m0, ids.tip_site, q, t, cfg.ik, home_7)
            )(q_Bx7, target_Bx7)

        def models(pert):
            return perturb.apply_to_batch(m0, pert, ids)

        def init(pert: perturb.Perturbation, planner_state):
            m_B = models(pert)
            q0_Bx7 = jax.vmap(lambda p: perturb.initial_qpos(home_7, p))(pert)

            def init_data(m, q0):
                d = mjx.make_data(m).replace(qpos=jnp.append(q0, 0.0), ctrl=q0)  # slide relaxed
                return mjx.forward(m, d)

            d_B = jax.vmap(init_data, in_axes=(m_axes, 0))(m_B, q0_Bx7)
            canvas_B = jnp.zeros((q0_Bx7.shape[0], cfg.ink.size, cfg.ink.size), jnp.float32)
            step0 = jnp.zeros(q0_Bx7.shape[0], jnp.int32)
            # The table, the sheet, the camera and the light stay put within an episode: their
            # part of every image is traced once (docs/decisions.md#static-image).
            static_B = jax.vmap(prepare, in_axes=(m_axes, 0, 0))(m_B, d_B, pert.lighting)
            obs_B = jax.vmap(observe, in_axes=(m_axes, 0, 0, 0, 0, 0))(
                m_B, d_B, canvas_B, pert.lighting, static_B, step0
            )
            carry = (d_B, q0_Bx7, q0_Bx7, canvas_B, planner_state, obs_B, static_B)
            first = dict(
                pose=obs_B.pose_7, qpos=d_B.qpos[:, :7], comp=obs_B.compression, target=obs_B.pose_7
            )
            if cfg.record_images:
                first["image"] = obs_B.image_HxWx3
            if hasattr(planner_state, "trace"):
                first["trace"] = planner_state.trace
            return carry, first

        def chunk(carry, pert: perturb.Perturbation, k0, steps_B, planner):
            m_B = models(pert)

            def control_step(carry, k):
                d_B, qcmd_Bx7, qsent_prev_Bx7, canvas_B, pstate_B, obs_B, static_B = carry
                with jax.named_scope("planner"):
                    target_Bx7, pstate_B = jax.vmap(planner)(pstate_B, obs_B)
                with jax.named_scope("ik"):
                    qnext_Bx7 = solve_ik(qcmd_Bx7, target_Bx7.astype(jnp.float32))
                # The seed's joint tracking noise, a fresh draw per control step.
                noise_Bx7 = jax.vmap(
                    lambda p: (
                        p.tracking_noise_std
                        * jax.random.normal(jax.random.fold_in(p.noise_key, k), (7,))
                    )
                )(pert)
                qsent_Bx7 = qnext_Bx7 + noise_Bx7
                prev_nib_Bx4 = jax.vmap(brush_sample, in_axes=(0, None))(d_B, ids)
                with jax.named_scope("physics"):
                    d_B, nibs_BxNx4 = jax.vmap(physics, in_axes=(m_axes, 0, 0, 0))(
                        m_B, d_B, qsent_prev_Bx7, qsent_Bx7
                    )

                def inks(canvas, prev_nib_4, nibs_Nx4, d):
                    pts = jnp.concatenate([prev_nib_4[None], nibs_Nx4], axis=0)
                    return world_ink.deposit_samples(
                        canvas, pts, d.xpos[ids.paper_body], d.xmat[ids.paper_body], cfg.ink
                    )

                with jax.named_scope("ink"):
                    inked_B = jax.vmap(inks)(canvas_B, prev_nib_Bx4, nibs_BxNx4, d_B)
                    # An episode's canvas is final once its own steps are done.
                    live_B = k < steps_B - 1
                    canvas_B = jnp.where(live_B[:, None, None], inked_B, canvas_B)
                with jax.named_scope("render"):
                    obs_B = jax.vmap(observe, in_axes=(m_axes, 0, 0, 0, 0, 0))(
                        m_B, d_B, canvas_B, pert.lighting, static_B, obs_B.step + 1
                    )
                out = dict(
                    pose=obs_B.pose_7, qpos=d_B.qpos[:, :7], comp=obs_B.compression,
                    target=target_Bx7,
                )  # fmt: skip
                if cfg.record_images:
                    out["image"] = obs_B.image_HxWx3
                if hasattr(pstate_B, "trace"):
                    out["trace"] = pstate_B.trace
                return (d_B, qnext_Bx7, qsent_Bx7, canvas_B, pstate_B, obs_B, static_B), out

            return jax.lax.scan(control_step, carry, k0 + jnp.arange(cfg.chunk))

        return jax.jit(init), jax.jit(chunk, donate_argnums=0)

    def rollout(
        self,
        planner: Planner,
        planner_state: Any,
        pert: perturb.Perturbation,
        num_steps: int,
        progress: bool = False,
        steps_B=None,
        desc: str = "rollout",
        on_chunk: Callable[[int], None] | None = None,
    ) -> Rollout:
        """Runs `num_steps` control steps (including the initial state) for every seed.

        The control steps run in jitted chunks of `cfg.chunk` steps (each a `lax.scan`),
        so one compilation serves every rollout length and a progress bar can follow. An
        episode shorter than the rollout (`steps_B`) stops inking after its own steps; its
        rows after them are the arm's further motion, for the caller to cut
        (`calligrax.world.episodes.rollout`).

        Args:
          planner: the per-seed planner (see the module docstring).
          planner_state: its batched initial state (leading axis B).
          pert: batched perturbations (leading axis B), e.g. from `perturbations`.
          num_steps: T, the number of control steps recorded (T - 1 are executed).
          progress: show a tqdm progress bar over control steps.
          steps_B: each episode's control steps, int (B,), each <= num_steps (None: all
            num_steps).
          desc: the progress bar's label.
          on_chunk: called with the control steps of each chunk once it has run.

        Returns:
          A `Rollout` of NumPy arrays.
        """
        from tqdm.auto import tqdm  # noqa: PLC0415

        if not isinstance(planner, jax.tree_util.Partial):
            planner = jax.tree_util.Partial(planner)
        with self._build_lock:
            if self._compiled is None:
                self._compiled = self._build()
        init, chunk = self._compiled
        self._ik_seconds = 0.0
        t0 = time.perf_counter()
        batch = len(pert.noise_key)
        steps_B = np.full(batch, num_steps) if steps_B is None else np.asarray(steps_B)
        if steps_B.shape != (batch,) or steps_B.min() < 1 or steps_B.max() > num_steps:
            raise ValueError(f"steps_B {steps_B}: one length in 1..{num_steps} per episode")
        pert, planner_state, steps_B = self._place(
            (pert, planner_state, steps_B.astype(np.int32)), batch
        )
        carry, first = init(pert, planner_state)
        parts = [jax.tree.map(lambda x: np.asarray(x)[None], first)]
        n_chunks = -(-(num_steps - 1) // self.cfg.chunk)
        bar = tqdm(total=num_steps - 1, desc=desc, unit="step", disable=not progress)
        for c in range(n_chunks):
            carry, outs = chunk(carry, pert, jnp.int32(c * self.cfg.chunk), steps_B, planner)
            parts.append(jax.tree.map(np.asarray, outs))
            done = min(self.cfg.chunk, num_steps - 1 - c * self.cfg.chunk)
            bar.update(done)
            if on_chunk is not None:
                on_chunk(done)
        bar.close()
        canvas = np.asarray(carry[3])[:batch]
        seconds = time.perf_counter() - t0

        # (T, B, ...) -> (B, T, ...), cut to num_steps and to the seeds asked for.
        def stack(*leaves):
            return np.swapaxes(np.concatenate(leaves, axis=0)[:num_steps, :batch], 0, 1)

        traj = {k: jax.tree.map(stack, *[p[k] for p in parts]) for k in parts[0]}
        return Rollout(
            pose_BxTx7=traj["pose"],
            qpos_BxTx7=traj["qpos"],
            compression_BxT=traj["comp"],
            target_BxTx7=traj["target"],
            image_BxTxHxWx3=traj.get("image"),
            canvas_BxHxW=canvas,
            seconds=seconds,
            ik_seconds=self._ik_seconds,
            trace=traj.get("trace"),
        )
