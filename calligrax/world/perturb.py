"""Seeded perturbations of the evaluation conditions: lighting, initial pose, paper and camera.

A seed fixes one perturbation. Every quantity is drawn as standard normals from
`jax.random.key(seed)` (one named key per quantity) and only then scaled, so a seed's perturbation
has the same direction at every scale: offsets, angles, log-intensities and the temperature shift
are proportional to the scale (up to the temperature clip), and scale 0 gives exactly the nominal
condition, bit for bit. The nominal condition is the arm's own: its joints track with the
documented repeatability noise at every scale (0 included), drawn per seed, so the nominal
episodes of different seeds are different episodes.

Distributions at scale 1 (`lighting_scale` scales the first four rows, `pose_scale` the rest; every
z is its own standard normal):

| quantity | distribution at scale 1 |
| --- | --- |
| light direction | nominal rotated by abs(z) x 25 deg about the horizontal axis (z1, z2, 0)/norm |
| light intensity | diffuse x exp(0.3 z) |
| colour temperature | T = clip(6500 K + 1500 K z, 2500 K, 10000 K), tint on the diffuse (below) |
| ambient | ambient x exp(0.4 z) |
| initial joints | home qpos + 0.05 rad z, each of the 7 joints |
| paper position | x, y: 5 mm z each; height: 1 mm z (a table levelled by hand; the table moves with it) |
| camera position | 1 cm z per world axis (in the camera's parent frame) |
| camera rotation | axis-angle 2 deg z per axis, in the camera's own frame |
| tracking noise | std 0.0002 rad per joint per control step at every scale, nominal too (the rollout draws it from `noise_key`) |

Colour temperature tint: tint_c = exp(a_c dm + b_c dm^2), dm = 1e6 (6500 - T) / (6500 T) the shift
in mired, a = (3.277e-3, -3.681e-4, -6.277e-3), b = (-2.086e-6, -2.492e-6, -6.974e-6). The
coefficients are a least-squares fit (over 2500..10000 K) to the linear-sRGB colour of a
Planckian radiator at unit luminance (CIE 1931 matching functions in the analytic fit of Wyman,
Sloan & Shirley 2013), divided by its colour at 6500 K, so 6500 K is exactly white. Fit error:
below 0.7 % for red and green, below 4.5 % for blue (worst at 2500 K). E.g. 3000 K gives
(1.68, 0.86, 0.26), 10000 K (0.84, 1.01, 1.38). The tint colours the light's diffuse; the
ambient keeps its colour.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.world.render import Lighting

LIGHT_ANGLE_STD = np.deg2rad(25.0)  # rad
LIGHT_INTENSITY_LOG_STD = 0.3
NOMINAL_TEMPERATURE = 6500.0  # K
TEMPERATURE_STD = 1500.0  # K
TEMPERATURE_RANGE = (2500.0, 10000.0)  # K
AMBIENT_LOG_STD = 0.4
QPOS_STD = 0.05  # rad
PAPER_STD_3 = (0.005, 0.005, 0.001)  # m
CAMERA_POS_STD = 0.01  # m
CAMERA_ROT_STD = np.deg2rad(2.0)  # rad
TRACKING_NOISE_STD = 0.0002  # rad
EVAL_SEED_LIMIT = 1_000_000
"""Evaluation draws its perturbation seeds below this; training's rollouts (DAgger's,
`calligrax.train.dagger`) draw theirs from here up, so the two never share a seed."""
"""Why this size: while writing the tip moves ||J|| = 1.0 m per rad of joint motion (the
Frobenius norm of the tip's translation Jacobian over the seven joints; median over 永's
pen-down steps, 0.97 to 1.07), so 0.0002 rad per joint is 0.2 mm RMS of commanded tip jitter
per step, about UFACTORY's published repeatability of the xArm7
(+-0.1 mm). The earlier 0.002 rad (2 mm a step, over 1 mm of it in the press depth) blotted the
expert's own writing (stray ink 0.27: no seed complete), so the condition measured the noise,
not the policy."""
N_JOINTS = 7

_TINT_A_3 = (3.277e-3, -3.681e-4, -6.277e-3)  # per mired
_TINT_B_3 = (-2.086e-6, -2.492e-6, -6.974e-6)  # per mired^2


FACTORS = (
    "light_direction",
    "light_intensity",
    "light_colour",
    "ambient",
    "initial_joints",
    "sheet_xy",
    "sheet_height",
    "camera_pose",
)
"""The perturbed quantities, as `sample_perturbation(factors=...)` names them: one factor each
(`camera_pose` is the camera's position and rotation together)."""

MAX_SCALE = 10.0
"""The largest perturbation scale: at 10 the paper's height spread (1 mm) is 10 mm and the
initial joints' 0.5 rad; beyond it the episode no longer measures writing."""


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    """How strongly evaluation conditions are perturbed (1 = the documented distributions).

    Attributes:
      lighting_scale: multiplies the spreads of light direction, intensity, colour temperature
        and ambient (0 = nominal lighting).
      pose_scale: multiplies the spreads of initial joints, paper and camera placement (0 =
        nominal; the tracking noise is the arm's and does not scale).
    """

    lighting_scale: float = 1.0
    pose_scale: float = 1.0

    def __post_init__(self):
        for name in ("lighting_scale", "pose_scale"):
            value = getattr(self, name)
            if not np.isfinite(value) or not 0 <= value <= MAX_SCALE:
                raise ConfigError(
                    f"PerturbConfig.{name} = {value}; give a value in [0, {MAX_SCALE:g}] "
                    "(1 is the documented distribution)"
                )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Perturbation:
    """One seed's perturbation (a pytree; leaves get a leading axis when batched).

    Attributes:
      lighting: the perturbed light.
      qpos0_offset_7: offset of the initial arm joints from home [rad].
      paper_offset_3: offset of the paper body: x, y in-plane, z height [m].
      camera_pos_offset_3: offset of the camera position in its parent frame [m].
      camera_rot_3: small rotation of the camera in its own frame, axis-angle [rad].
      tracking_noise_std: std of the per-step joint tracking noise [rad] (`TRACKING_NOISE_STD`).
      noise_key: jax key for drawing the per-step tracking noise (fold in the step index).
    """

    lighting: Lighting
    qpos0_offset_7: jax.Array
    paper_offset_3: jax.Array
    camera_pos_offset_3: jax.Array
    camera_rot_3: jax.Array
    tracking_noise_std: jax.Array
    noise_key: jax.Array


def temperature_tint(temperature: jax.Array) -> jax.Array:
    """RGB tint of a light of colour temperature T [K], exactly (1, 1, 1) at 6500 K. ...x3."""
    t = jnp.asarray(temperature, jnp.float32)[..., None]
    # Written as a difference so that T = 6500 gives dm = 0 exactly.
    dm = 1e6 * (NOMINAL_TEMPERATURE - t) / (NOMINAL_TEMPERATURE * t)
    return jnp.exp(jnp.asarray(_TINT_A_3) * dm + jnp.asarray(_TINT_B_3) * dm * dm)


def _rotate(v_3: jax.Array, axis_3: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues rotation of v about the unit axis by angle [rad]; exactly v at angle 0."""
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    return v_3 * cos + jnp.cross(axis_3, v_3) * sin + axis_3 * (axis_3 @ v_3) * (1 - cos)


def sample_perturbation(
    seed: int | jax.Array,
    lighting_scale: float | jax.Array,
    pose_scale: float | jax.Array,
    nominal: Lighting,
    factors: tuple[str, ...] = FACTORS,
) -> Perturbation:
    """Draws the perturbation of one seed (see the module docstring for the distributions).

    Args:
      seed: integer seed (a traced int is fine, e.g. under vmap).
      lighting_scale: spread of the lighting perturbation (0 = nominal lighting).
      pose_scale: spread of the pose perturbation (0 = nominal poses).
      nominal: the unperturbed lighting (`calligrax.world.render.nominal_lighting`).
      factors: the quantities perturbed (names from `FACTORS`, static); the others stay
        nominal. A seed draws the same values whichever factors are on.

    Returns:
      The seed's `Perturbation`.
    """
    check_factors(factors)
    on = {f: float(f in factors) for f in FACTORS}
    key = jax.random.key(seed)
    (
        key_light_axis,
        key_light_angle,
        key_intensity,
        key_temperature,
        key_ambient,
        key_qpos,
        key_paper,
        key_camera_pos,
        key_camera_rot,
        key_noise,
    ) = jax.random.split(key, 10)
    normal = jax.random.normal

    axis_xy = normal(key_light_axis, (2,))
    axis_3 = jnp.append(axis_xy / jnp.maximum(jnp.linalg.norm(axis_xy), 1e-12), 0.0)
    light = lambda name: lighting_scale * on[name]  # noqa: E731
    pose = lambda name: pose_scale * on[name]  # noqa: E731
    angle = jnp.abs(normal(key_light_angle, ())) * LIGHT_ANGLE_STD * light("light_direction")
    direction_3 = _rotate(nominal.direction_3, axis_3, angle)
    intensity = jnp.exp(
        normal(key_intensity, ()) * LIGHT_INTENSITY_LOG_STD * light("light_intensity")
    )
    temperature = jnp.clip(
        NOMINAL_TEMPERATURE + normal(key_temperature, ()) * TEMPERATURE_STD * light("light_colour"),
        *TEMPERATURE_RANGE,
    )
    ambient = jnp.exp(normal(key_ambient, ()) * AMBIENT_LOG_STD * light("ambient"))
    paper_scale_3 = jnp.asarray(
        [pose("sheet_xy"), pose("sheet_xy"), pose("sheet_height")], jnp.float32
    )
    lighting = Lighting(
        direction_3=direction_3,
        diffuse_3=nominal.diffuse_3 * intensity * temperature_tint(temperature),
        ambient_3=nominal.ambient_3 * ambient,
    )
    return Perturbation(
        lighting=lighting,
        qpos0_offset_7=normal(key_qpos, (N_JOINTS,)) * QPOS_STD * pose("initial_joints"),
        paper_offset_3=normal(key_paper, (3,)) * jnp.asarray(PAPER_STD_3) * paper_scale_3,
        camera_pos_offset_3=normal(key_camera_pos, (3,)) * CAMERA_POS_STD * pose("camera_pose"),
        camera_rot_3=normal(key_camera_rot, (3,)) * CAMERA_ROT_STD * pose("camera_pose"),
        tracking_noise_std=jnp.asarray(TRACKING_NOISE_STD, jnp.float32),
        noise_key=key_noise,
    )


def check_factors(factors: tuple[str, ...]) -> None:
    """Refuses factor names outside `FACTORS` (`ConfigError`, naming the valid ones)."""
    unknown = [f for f in factors if f not in FACTORS]
    if unknown or isinstance(factors, str):
        raise ConfigError(
            f"unknown perturbation factor(s) {unknown or factors!r}: choose among {', '.join(FACTORS)}"
        )


def sample_batch(
    seeds: jax.Array,
    lighting_scale: float | jax.Array,
    pose_scale: float | jax.Array,
    nominal: Lighting,
    factors: tuple[str, ...] = FACTORS,
) -> Perturbation:
    """`sample_perturbation` vmapped over seeds_B; every leaf gets a leading axis B."""
    sample = jax.vmap(
        lambda s, ls, ps, nom: sample_perturbation(s, ls, ps, nom, tuple(factors)),
        in_axes=(0, None, None, None),
    )
    return sample(jnp.asarray(seeds), lighting_scale, pose_scale, nominal)


def apply_to_model(mjx_model: mjx.Model, pert: Perturbation, ids) -> mjx.Model:
    """Moves the paper (with the table under it) and the camera of the model by the perturbation.

    The paper body moves by `paper_offset_3`. The sheet lies on the table (its bottom face is the
    table top), so a lower sheet means a lower table: the geoms of the world body (the table) move
    by the same height offset, otherwise a sheet lowered by more than its half thickness would
    vanish into the table. The table is purely visual, so only the images see that.

    Vmap-friendly: `apply_to_batch` batches only the fields this changes (`model_axes`). Run
    `calligrax.world.render.kinematics` (or `mjx.forward`) on the data afterwards so the poses follow.

    Args:
      mjx_model: MJX model.
      pert: one (unbatched) perturbation.
      ids: static scene ids with int fields `paper_body` and `camera`
        (`calligrax.world.scene.SceneIds`).

    Returns:
      The model with `body_pos[paper_body]`, `geom_pos` of the world body's geoms,
      `cam_pos[camera]` and `cam_quat[camera]` changed.
    """
    cam = ids.camera
    cam_quat_4 = geometry.quat_mul(
        mjx_model.cam_quat[cam], geometry.axis_angle_quat(pert.camera_rot_3)
    )
    (world_geoms,) = np.nonzero(np.asarray(mjx_model.geom_bodyid) == 0)
    return mjx_model.replace(
        body_pos=mjx_model.body_pos.at[ids.paper_body].add(pert.paper_offset_3),
        geom_pos=mjx_model.geom_pos.at[world_geoms, 2].add(pert.paper_offset_3[2]),
        cam_pos=mjx_model.cam_pos.at[cam].add(pert.camera_pos_offset_3),
        cam_quat=mjx_model.cam_quat.at[cam].set(cam_quat_4),
    )


def model_axes(mjx_model: mjx.Model) -> mjx.Model:
    """vmap axes for a model batched by `apply_to_batch`: 0 on the perturbed fields, else None."""
    axes = jax.tree.map(lambda _: None, mjx_model)
    return axes.replace(body_pos=0, geom_pos=0, cam_pos=0, cam_quat=0)


def apply_to_batch(mjx_model: mjx.Model, perts: Perturbation, ids) -> mjx.Model:
    """`apply_to_model` over a batch of perturbations, batching only the perturbed fields.

    Returns:
      A model whose `body_pos`, `geom_pos`, `cam_pos`, `cam_quat` have a leading axis B; every
      other field is shared. vmap over it with `in_axes=model_axes(mjx_model)`.
    """
    apply = jax.vmap(apply_to_model, in_axes=(None, 0, None), out_axes=model_axes(mjx_model))
    return apply(mjx_model, perts, ids)


def initial_qpos(home_qpos_7: jax.Array, pert: Perturbation) -> jax.Array:
    """Initial arm joints: home plus the seed's offset [rad]. ...x7 (broadcasts over batches)."""
    return jnp.asarray(home_qpos_7) + pert.qpos0_offset_7
