"""Batched, in-graph camera images of the scene by ray casting with `mujoco.mjx.ray`.

MJX's JAX implementation has no rasterizer, so each pixel casts one ray (`mjx.ray`, vmapped over
pixels) and is shaded where the ray lands:

    colour = albedo * (ambient + diffuse * max(0, n . -direction) * lit)

with `n` the analytic surface normal of the geom that was hit (plane, sphere, capsule, ellipsoid,
box, cylinder; meshes and height fields are shaded as if facing the camera) and `lit` 0 where a
second ray from the hit point toward the light is blocked (hard shadows, `RenderConfig.shadows`).
Rays that hit nothing take `RenderConfig.background_rgb`. Everything is pure JAX, so `render` jits
and vmaps over batches of data, canvases, lightings and over models with per-seed fields
(`cam_pos`, `cam_quat`, `body_pos`, ...).

Camera: MuJoCo's pinhole convention. The camera looks along its frame's -z with +y up and +x to the
right; `cam_fovy` is the vertical field of view in degrees; pixel (row r, col c) has its centre at
camera-frame direction ((2 (c + 0.5) / W - 1) tan(fovy/2) W / H, (1 - 2 (r + 0.5) / H) tan(fovy/2),
-1), so row 0 is the top of the image. Checked against `mujoco.Renderer` (tests/test_render.py).

Colours follow MuJoCo: a geom with a material takes the material's rgba unless its own rgba differs
from the default (0.5, 0.5, 0.5, 1). Textures are ignored, except that the ink canvas is textured
onto the paper geom: a hit on the paper is mapped into the paper body frame (`Data.xpos`/`xmat` of
`ids.paper_body`), texel (i, j) having its centre at x = hx - (i + 0.5) res_x,
y = hy - (j + 0.5) res_y where (hx, hy) are the paper geom's half sizes and res = 2 h / canvas shape
(0.5 mm for the 300x300 canvas on the 0.15 m sheet), and the albedo is
mix(paper colour, `ink_rgb`, ink). A 64x64 `overview` pixel spans 7-10 texels on the paper, so
point sampling would alias thin strokes into broken dots. The canvas is therefore area-filtered:
each pixel averages the ink over the texel-space bounding box of its footprint (the pixel's
projection onto the paper plane, from the analytic ray derivatives), at least one texel wide, read
exactly from a summed-area table. With a footprint of one texel this equals bilinear interpolation
between texel centres; `RenderConfig(canvas_antialias=False)` always uses that one-texel box, i.e.
plain bilinear sampling.

On the CPU the pixels are cast in a loop over chunks of `RenderConfig.ray_batch` rays, which keeps
the per-geom intermediates in cache (2-3x faster for a batch of 64 images than all rays at once).

Visibility matches MuJoCo's default: geoms in groups 0-2 (`RenderConfig.geomgroup`) whose
effective alpha is non-zero. Invisible collision geoms (the `paper_contact` plane) are skipped that
way; their ray tests are not even traced for excluded groups.

`render` is the reference; the rollout renders each step with `calligrax.world.static_image`
(the static scene traced once per episode, the arm each step), which equals it without shadows.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from calligrax.errors import ConfigError

CPU_RAY_BATCH = 128
"""Rays per loop step on the CPU (see `RenderConfig.ray_batch`)."""

# MuJoCo's internal default geom rgba: a geom with a material and this rgba shows the material's.
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static settings of the ray-cast camera.

    Attributes:
      height: image height [pixels].
      width: image width [pixels].
      shadows: cast a second ray per pixel toward the light for hard shadows (about 2x the cost).
      background_rgb: colour of rays that hit nothing, linear RGB in [0, 1].
      ink_rgb: colour of full ink (canvas value 1) on the paper, linear RGB in [0, 1].
      canvas_antialias: average the canvas over each pixel's footprint (True) or sample it
        bilinearly at the hit point (False).
      geomgroup: visible geom groups 0..5 (MuJoCo's default shows groups 0, 1, 2).
      shadow_bias: offset of the shadow ray's origin along the surface normal [m], so the ray does
        not hit the surface it starts on.
      ray_batch: rays cast per step of a loop over the image's pixels; None picks by backend:
        `CPU_RAY_BATCH` on the CPU (cache-sized steps are 2-3x faster there), all pixels at once
        on accelerators.
    """

    height: int = 64
    width: int = 64
    shadows: bool = True
    background_rgb: tuple[float, float, float] = (0.55, 0.60, 0.65)
    ink_rgb: tuple[float, float, float] = (0.02, 0.02, 0.02)
    canvas_antialias: bool = True
    geomgroup: tuple[bool, bool, bool, bool, bool, bool] = (True, True, True, False, False, False)
    shadow_bias: float = 1e-4
    ray_batch: int | None = None

    def __post_init__(self):
        if self.height < 1 or self.width < 1:
            raise ConfigError(
                f"RenderConfig: image size {self.height}x{self.width} must be at least 1x1 pixels"
            )
        if len(self.geomgroup) != mujoco.mjNGROUP:
            raise ConfigError(
                f"RenderConfig.geomgroup has {len(self.geomgroup)} entries; "
                f"give one bool per geom group ({mujoco.mjNGROUP})"
            )
        if self.ray_batch is not None and self.ray_batch < 1:
            raise ConfigError(
                f"RenderConfig.ray_batch = {self.ray_batch}; give a positive count or None (auto)"
            )
        for name, rgb in (("background_rgb", self.background_rgb), ("ink_rgb", self.ink_rgb)):
            if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
                raise ConfigError(f"RenderConfig.{name} = {rgb}; give 3 values in [0, 1]")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Lighting:
    """One directional light plus ambient light (a pytree; leaves may carry batch axes).

    Attributes:
      direction_3: unit vector in the world frame along which the light travels (from the light
        toward the scene), like MuJoCo's `light_dir`.
      diffuse_3: diffuse RGB of the light (intensity x colour), linear, ~[0, 1] per channel.
      ambient_3: ambient RGB (headlight ambient plus the light's ambient), linear.
    """

    direction_3: jax.Array
    diffuse_3: jax.Array
    ambient_3: jax.Array


def nominal_lighting(model: mujoco.MjModel, light: str = "sun") -> Lighting:
    """The scene's own lighting: the named light's direction and diffuse, and ambient.

    The light is treated as directional. Ambient is the headlight's ambient plus the light's
    ambient; the headlight's diffuse and all specular terms are not modelled.

    Args:
      model: the compiled scene.
      light: name of the light.

    Returns:
      Unbatched `Lighting` (float32 3-vectors).

    Raises:
      ConfigError: the model has no light of that name.
    """
    light_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, light)
    if light_id < 0:
        names = [model.light(i).name for i in range(model.nlight)]
        raise ConfigError(f"no light named {light!r} in the model; lights: {names}")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # light_xdir is set by mj_camlight, not mj_kinematics
    direction = data.light_xdir[light_id] / np.linalg.norm(data.light_xdir[light_id])
    ambient = np.asarray(model.vis.headlight.ambient) + model.light_ambient[light_id]
    return Lighting(
        direction_3=jnp.asarray(direction, jnp.float32),
        diffuse_3=jnp.asarray(model.light_diffuse[light_id], jnp.float32),
        ambient_3=jnp.asarray(ambient, jnp.float32),
    )


def kinematics(mjx_model: mjx.Model, mjx_data: mjx.Data) -> mjx.Data:
    """Updates the poses `render` reads: geoms, bodies and cameras from `qpos` and the model.

    `mjx.kinematics` alone leaves `cam_xpos`/`cam_xmat` stale (MJX sets them in `camlight`).
    After `mjx.forward` or `mjx.step` they are already current (for the qpos before the step's
    integration).

    Args:
      mjx_model: MJX model.
      mjx_data: MJX data.

    Returns:
      mjx_data with xpos/xmat, geom_xpos/geom_xmat, cam_xpos/cam_xmat and light poses set.

    Raises:
      ConfigError: qpos is not nq long (JAX would clamp the missing indices silently).
    """
    if mjx_data.qpos.shape[-1] != mjx_model.nq:
        raise ConfigError(
            f"qpos has {mjx_data.qpos.shape[-1]} entries, the model {mjx_model.nq}: give the 7 arm"
            " joints and the pen's compression (calligrax.world.scene)"
        )
    mjx_data = mjx.kinematics(mjx_model, mjx_data)
    mjx_data = mjx.com_pos(mjx_model, mjx_data)
    return mjx.camlight(mjx_model, mjx_data)


def camera_frame(
    mjx_model: mjx.Model, mjx_data: mjx.Data, cam_id: int, height: int, width: int
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Pixel rays on the camera's z = -1 plane, and their steps per pixel row and column.

    Returns:
      origin_3 [m], w_HxWx3 (unnormalized world directions), step_row_3 and step_col_3 (change
      of w from one pixel row / column to the next).
    """
    sensorsize = mjx_model.cam_sensorsize  # a jax array since mujoco-mjx 4.2: checked when concrete
    if not isinstance(sensorsize, jax.core.Tracer) and np.any(np.asarray(sensorsize)[cam_id] != 0):
        raise ConfigError(
            f"camera {cam_id} sets sensorsize/intrinsics; only fovy pinhole cameras are supported"
        )
    xmat_3x3 = mjx_data.cam_xmat[cam_id]
    half_h = jnp.tan(jnp.deg2rad(mjx_model.cam_fovy[cam_id]) / 2)
    half_w = half_h * width / height
    x_W = (2 * (jnp.arange(width) + 0.5) / width - 1) * half_w
    y_H = (1 - 2 * (jnp.arange(height) + 0.5) / height) * half_h
    w_cam_HxWx3 = jnp.stack(
        jnp.broadcast_arrays(x_W[None, :], y_H[:, None], -jnp.ones((1, 1))), axis=-1
    )
    w_HxWx3 = w_cam_HxWx3 @ xmat_3x3.T
    step_row_3 = -xmat_3x3[:, 1] * (2 * half_h / height)
    step_col_3 = xmat_3x3[:, 0] * (2 * half_w / width)
    return mjx_data.cam_xpos[cam_id], w_HxWx3, step_row_3, step_col_3


def camera_rays(
    mjx_model: mjx.Model, mjx_data: mjx.Data, cam_id: int, height: int, width: int
) -> tuple[jax.Array, jax.Array]:
    """World-frame rays through the pixel centres of a MuJoCo camera.

    Needs `mjx_data.cam_xpos`/`cam_xmat` up to date (run `kinematics` after changing qpos or
    camera fields).

    Args:
      mjx_model: MJX model.
      mjx_data: MJX data.
      cam_id: camera index (static).
      height: image height [pixels] (static).
      width: image width [pixels] (static).

    Returns:
      origin_3: the camera position [m].
      dirs_HxWx3: unit ray directions; row 0 is the image top, column 0 its left.
    """
    origin_3, w_HxWx3, _, _ = camera_frame(mjx_model, mjx_data, cam_id, height, width)
    return origin_3, w_HxWx3 / jnp.linalg.norm(w_HxWx3, axis=-1, keepdims=True)


def effective_rgba(mjx_model: mjx.Model) -> jax.Array:
    """Per-geom rgba as MuJoCo shows it: the material's unless the geom sets its own. Gx4."""
    has_mat_G = mjx_model.geom_matid >= 0
    is_default_G = jnp.all(mjx_model.geom_rgba == jnp.asarray(_DEFAULT_GEOM_RGBA), axis=-1)
    if mjx_model.mat_rgba.shape[0] == 0:
        return mjx_model.geom_rgba
    mat_rgba_Gx4 = mjx_model.mat_rgba[jnp.maximum(mjx_model.geom_matid, 0)]
    return jnp.where((has_mat_G & is_default_G)[:, None], mat_rgba_Gx4, mjx_model.geom_rgba)


def ray_model(mjx_model: mjx.Model, rgba_Gx4: jax.Array) -> mjx.Model:
    """The model as `mjx.ray` should see it: colours resolved, no materials.

    `mjx.ray` drops geoms by alpha, but reads a material's alpha even where the geom's own rgba
    takes precedence, and gathers from `mat_rgba` even when it is empty (it then fails). With
    the effective rgba and no material ids it culls exactly the invisible geoms.
    """
    return mjx_model.replace(
        geom_rgba=rgba_Gx4,
        geom_matid=jnp.full_like(mjx_model.geom_matid, -1),
        mat_rgba=jnp.ones((1, 4), mjx_model.geom_rgba.dtype),
    )


def _local_normal(gtype: jax.Array, size_3: jax.Array, p_3: jax.Array) -> jax.Array:
    """Outward surface normal (unnormalized) at local point p of a geom; 0 for other types."""
    safe_size_3 = jnp.where(size_3 > 0, size_3, 1.0)
    e_z = jnp.array([0.0, 0.0, 1.0])
    capsule = p_3 - e_z * jnp.clip(p_3[2], -size_3[1], size_3[1])
    ellipsoid = p_3 / jnp.square(safe_size_3)
    # Box: the face whose normalized coordinate is largest. Cylinder: cap or side, likewise.
    face = jnp.argmax(jnp.abs(p_3) / safe_size_3)
    box = jnp.where(jnp.arange(3) == face, jnp.sign(p_3), 0.0)
    radial = p_3 * jnp.array([1.0, 1.0, 0.0])
    on_cap = jnp.abs(p_3[2]) / safe_size_3[1] > jnp.linalg.norm(p_3[:2]) / safe_size_3[0]
    cylinder = jnp.where(on_cap, e_z * jnp.sign(p_3[2]), radial)
    g = mujoco.mjtGeom
    types = (g.mjGEOM_PLANE, g.mjGEOM_SPHERE, g.mjGEOM_CAPSULE, g.mjGEOM_ELLIPSOID)
    types += (g.mjGEOM_BOX, g.mjGEOM_CYLINDER)
    return jnp.select(
        [gtype == int(t) for t in types],
        [e_z, p_3, capsule, ellipsoid, box, cylinder],
        jnp.zeros(3),
    )


def _summed_area(canvas_HxW: jax.Array) -> jax.Array:
    """S[a, b] = sum of canvas[:a, :b], (H+1)x(W+1), float32."""
    s = jnp.cumsum(jnp.cumsum(canvas_HxW.astype(jnp.float32), axis=0), axis=1)
    return jnp.pad(s, ((1, 0), (1, 0)))


SAT_BLOCK = 20
"""Block length of `summed_area_blocked`'s in-block triangular products."""


def summed_area_blocked(canvas_HxW: jax.Array) -> jax.Array:
    """`_summed_area` by blocked prefix sums: equal up to float rounding, ~3x faster on the CPU.

    XLA lowers cumsum to reduce-window ops, slow on the CPU; here each axis is summed within blocks
    of `SAT_BLOCK` by a triangular matrix product, then the block totals are carried over.
    """
    n_h, n_w = canvas_HxW.shape
    k = SAT_BLOCK
    b_h, b_w = -(-n_h // k), -(-n_w // k)
    x = jnp.pad(canvas_HxW.astype(jnp.float32), ((0, b_h * k - n_h), (0, b_w * k - n_w)))
    # Down the rows: x as R = b_h blocks of k rows.
    lower_kxk = jnp.tril(jnp.ones((k, k), jnp.float32))
    rows_RxKxW = lower_kxk @ x.reshape(b_h, k, -1)
    carry_RxW = jnp.tril(jnp.ones((b_h, b_h), jnp.float32), -1) @ rows_RxKxW[:, -1]
    x = (rows_RxKxW + carry_RxW[:, None]).reshape(b_h * k, -1)
    # Along the columns: x as C = b_w blocks of k columns.
    cols_HxCxK = x.reshape(-1, b_w, k) @ lower_kxk.T
    carry_HxC = cols_HxCxK[..., -1] @ jnp.triu(jnp.ones((b_w, b_w), jnp.float32), 1)
    s = (cols_HxCxK + carry_HxC[..., None]).reshape(-1, b_w * k)[:n_h, :n_w]
    return jnp.pad(s, ((1, 0), (1, 0)))


def _integral(sat: jax.Array, u: jax.Array, v: jax.Array) -> jax.Array:
    """Integral of the canvas over [0, u] x [0, v] in texel units (u along rows, v along columns).

    The integral of a piecewise-constant image is bilinear inside each texel, so bilinear
    interpolation of the summed-area table is exact.
    """
    n_u, n_v = sat.shape[0] - 1, sat.shape[1] - 1
    u0 = jnp.clip(jnp.floor(u), 0, n_u - 1).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, n_v - 1).astype(jnp.int32)
    fu, fv = u - u0, v - v0
    top = sat[u0, v0] * (1 - fv) + sat[u0, v0 + 1] * fv
    bottom = sat[u0 + 1, v0] * (1 - fv) + sat[u0 + 1, v0 + 1] * fv
    return top * (1 - fu) + bottom * fu


def box_mean(
    sat: jax.Array, u: jax.Array, v: jax.Array, half_u: jax.Array, half_v: jax.Array
) -> jax.Array:
    """Mean canvas value over the box [u - half_u, u + half_u] x [v - half_v, v + half_v]."""
    n_u, n_v = sat.shape[0] - 1, sat.shape[1] - 1
    u_lo, u_hi = jnp.clip(u - half_u, 0, n_u), jnp.clip(u + half_u, 0, n_u)
    v_lo, v_hi = jnp.clip(v - half_v, 0, n_v), jnp.clip(v + half_v, 0, n_v)
    total = (
        _integral(sat, u_hi, v_hi)
        - _integral(sat, u_lo, v_hi)
        - _integral(sat, u_hi, v_lo)
        + _integral(sat, u_lo, v_lo)
    )
    area = (u_hi - u_lo) * (v_hi - v_lo)
    return jnp.clip(total / jnp.maximum(area, 1e-6), 0.0, 1.0)


def footprint(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    canvas_shape: tuple[int, int],
    ids,
    point_Px3: jax.Array,
    w_Px3: jax.Array,
    t_P: jax.Array,
    step_row_3: jax.Array,
    step_col_3: jax.Array,
    antialias: bool,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Each pixel's footprint on the paper plane in texels of canvas_shape: u_P, v_P, half_u_P,
    half_v_P.

    (u, v) is the hit point (u along canvas rows, v along columns); the halves are the
    unclipped half sizes of the footprint's bounding box (0 when not antialiased).
    """
    n_u, n_v = canvas_shape
    xpos_3 = mjx_data.xpos[ids.paper_body]
    xmat_3x3 = mjx_data.xmat[ids.paper_body]
    half_2 = mjx_model.geom_size[ids.paper_geom, :2]
    res_2 = 2 * half_2 / jnp.array([n_u, n_v])
    local_Px3 = (point_Px3 - xpos_3) @ xmat_3x3
    u_P = (half_2[0] - local_Px3[:, 0]) / res_2[0]
    v_P = (half_2[1] - local_Px3[:, 1]) / res_2[1]
    if not antialias:
        return u_P, v_P, jnp.zeros_like(u_P), jnp.zeros_like(v_P)
    # Ray differentials on the plane with normal n: P = o + t w, t = n.(p0 - o) / n.w, so a
    # step dw moves the hit by t (dw - w (n.dw) / (n.w)).
    normal_3 = xmat_3x3[:, 2]
    n_w_P = w_Px3 @ normal_3
    n_w_P = jnp.where(jnp.abs(n_w_P) > 1e-9, n_w_P, 1e-9)

    def texel_step(step_3):
        d_point_Px3 = t_P[:, None] * (step_3 - w_Px3 * ((step_3 @ normal_3) / n_w_P)[:, None])
        d_local_Px3 = d_point_Px3 @ xmat_3x3
        return d_local_Px3[:, 0] / res_2[0], d_local_Px3[:, 1] / res_2[1]

    du_row, dv_row = texel_step(step_row_3)
    du_col, dv_col = texel_step(step_col_3)
    return (
        u_P,
        v_P,
        0.5 * (jnp.abs(du_row) + jnp.abs(du_col)),
        0.5 * (jnp.abs(dv_row) + jnp.abs(dv_col)),
    )


def clip_halves(
    half_u: jax.Array, half_v: jax.Array, canvas_shape: tuple[int, int]
) -> tuple[jax.Array, jax.Array]:
    """Texel box half sizes kept between half a texel and the canvas size."""
    return jnp.clip(half_u, 0.5, canvas_shape[0]), jnp.clip(half_v, 0.5, canvas_shape[1])


def normals(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    gid_P: jax.Array,
    point_Px3: jax.Array,
    dir_Px3: jax.Array,
) -> jax.Array:
    """Unit world normals at the hits point_Px3 on geoms gid_P, facing the camera. Px3."""
    xmat_Px3x3 = mjx_data.geom_xmat[gid_P]
    offset_Px3 = point_Px3 - mjx_data.geom_xpos[gid_P]
    local_Px3 = jnp.einsum("pji,pj->pi", xmat_Px3x3, offset_Px3)
    gtype_P = jnp.asarray(mjx_model.geom_type)[gid_P]
    n_local_Px3 = jax.vmap(_local_normal)(gtype_P, mjx_model.geom_size[gid_P], local_Px3)
    n_Px3 = jnp.einsum("pij,pj->pi", xmat_Px3x3, n_local_Px3)
    n_len_P = jnp.linalg.norm(n_Px3, axis=-1, keepdims=True)
    n_Px3 = jnp.where(n_len_P > 1e-12, n_Px3 / jnp.maximum(n_len_P, 1e-12), -dir_Px3)
    # Planes and thin boxes seen from behind: shade the side the camera sees.
    return n_Px3 * jnp.where(jnp.sum(n_Px3 * dir_Px3, axis=-1) > 0, -1.0, 1.0)[:, None]


def ray_batch(cfg: RenderConfig, n_pixels: int) -> int:
    """Rays per step of the loop over pixels: `cfg.ray_batch`, or by backend when None."""
    if cfg.ray_batch is not None:
        return cfg.ray_batch
    return CPU_RAY_BATCH if jax.default_backend() == "cpu" else n_pixels


def map_chunks(fn, chunk: int, *xs_P):
    """fn over the leading axis P of xs_P in a loop over chunks of `chunk` rows (last one padded).

    A loop over chunks of rays keeps the per-geom intermediates in cache on the CPU (2-3x faster
    than all rays at once, also under an outer vmap over seeds).
    """
    n = xs_P[0].shape[0]
    if chunk >= n:
        return fn(*xs_P)
    n_chunks = -(-n // chunk)

    def split(x):
        pad = [(0, n_chunks * chunk - n)] + [(0, 0)] * (x.ndim - 1)
        return jnp.pad(x, pad, mode="edge").reshape(n_chunks, chunk, *x.shape[1:])

    out = jax.lax.map(lambda c: fn(*c), tuple(split(x) for x in xs_P))
    return jax.tree.map(lambda y: y.reshape(-1, *y.shape[2:])[:n], out)


def render(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    canvas_HxW: jax.Array,
    lighting: Lighting,
    cam_id: int,
    ids,
    cfg: RenderConfig = RenderConfig(),
) -> jax.Array:
    """Ray-cast RGB image of camera `cam_id`, with the ink canvas on the paper.

    Pure and jittable; vmap it over data, canvases, lightings and model fields for batches. Needs
    the poses in `mjx_data` up to date (`kinematics` in this module, or `mjx.forward`).

    Args:
      mjx_model: MJX model.
      mjx_data: MJX data with current poses (see `kinematics`).
      canvas_HxW: float ink canvas in [0, 1] (1 = full ink) covering the paper sheet, row 0 at
        the paper's +x edge, column 0 at its +y edge.
      lighting: the light (unbatched inside the call).
      cam_id: camera index (static).
      ids: static ids of the scene with int fields `paper_body` and `paper_geom`
        (`calligrax.world.scene.SceneIds`).
      cfg: static render settings.

    Returns:
      image_HxWx3: uint8 RGB, row 0 at the top.
    """
    origin_3, w_HxWx3, step_row_3, step_col_3 = camera_frame(
        mjx_model, mjx_data, cam_id, cfg.height, cfg.width
    )
    rgba_Gx4 = effective_rgba(mjx_model)
    visible = ray_model(mjx_model, rgba_Gx4)
    geomgroup = tuple(int(g) for g in cfg.geomgroup)
    sat = _summed_area(canvas_HxW)

    def cast(pnt_3, vec_3):
        return mjx.ray(visible, mjx_data, pnt_3, vec_3, geomgroup=geomgroup)

    def shade(w_Px3):
        """uint8 RGB of the rays w_Px3 (unnormalized directions from the camera). Px3."""
        w_norm_P = jnp.linalg.norm(w_Px3, axis=-1)
        dir_Px3 = w_Px3 / w_norm_P[:, None]
        with jax.named_scope("primary_rays"):
            dist_P, geom_P = jax.vmap(cast, in_axes=(None, 0))(origin_3, dir_Px3)
        hit_P = geom_P >= 0
        gid_P = jnp.maximum(geom_P, 0)
        dist_P = jnp.where(hit_P, dist_P, 0.0)
        point_Px3 = origin_3 + dist_P[:, None] * dir_Px3

        with jax.named_scope("normals"):
            n_Px3 = normals(mjx_model, mjx_data, gid_P, point_Px3, dir_Px3)

        with jax.named_scope("canvas"):
            u_P, v_P, half_u_P, half_v_P = footprint(
                mjx_model,
                mjx_data,
                canvas_HxW.shape,
                ids,
                point_Px3,
                w_Px3,
                dist_P / w_norm_P,
                step_row_3,
                step_col_3,
                cfg.canvas_antialias,
            )
            half_u_P, half_v_P = clip_halves(half_u_P, half_v_P, canvas_HxW.shape)
            ink_P = box_mean(sat, u_P, v_P, half_u_P, half_v_P)
            albedo_Px3 = rgba_Gx4[gid_P, :3]
            on_paper_P = hit_P & (gid_P == ids.paper_geom)
            inked_Px3 = albedo_Px3 + ink_P[:, None] * (jnp.asarray(cfg.ink_rgb) - albedo_Px3)
            albedo_Px3 = jnp.where(on_paper_P[:, None], inked_Px3, albedo_Px3)

        to_light_3 = -lighting.direction_3
        lambert_P = jnp.maximum(n_Px3 @ to_light_3, 0.0)
        if cfg.shadows:
            with jax.named_scope("shadow_rays"):
                shadow_origin_Px3 = point_Px3 + cfg.shadow_bias * n_Px3
                blocker_P = jax.vmap(cast, in_axes=(0, None))(shadow_origin_Px3, to_light_3)[1]
            lambert_P = jnp.where(blocker_P >= 0, 0.0, lambert_P)
        rgb_Px3 = albedo_Px3 * (lighting.ambient_3 + lambert_P[:, None] * lighting.diffuse_3)
        rgb_Px3 = jnp.where(hit_P[:, None], rgb_Px3, jnp.asarray(cfg.background_rgb))
        return jnp.round(jnp.clip(rgb_Px3, 0.0, 1.0) * 255).astype(jnp.uint8)

    w_Px3 = w_HxWx3.reshape(-1, 3)
    image_Px3 = map_chunks(shade, ray_batch(cfg, w_Px3.shape[0]), w_Px3)
    return image_Px3.reshape(cfg.height, cfg.width, 3)
