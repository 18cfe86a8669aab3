"""Camera images of an episode, where only the arm moves: the static scene traced once.

Static and moving geoms: within an episode only the arm moves (and the ink changes). So
`prepare_static` casts every pixel's ray once, against the geoms of bodies welded to the world
(table, arm base, paper), into a `StaticView`; each step `render_moving` casts only the pixels in
the image boxes of the moving geoms' bounding spheres, against only those geoms, and lays the
hits nearer than the static ones over the static view with the current ink. Without shadows
only: it equals `render(cfg with shadows=False)` up to float rounding (at most 1/255, on about
0.1 % of the pixels, all on the inked paper). 64 seeds on the 2-core CPU: about 3x faster with
the pen in view, 5-6x with the arm out of it (docs/decisions.md#static-image).

`render` (`calligrax.world.render`) is the reference these images are checked against.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from calligrax.errors import ConfigError
from calligrax.world import render


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StaticView:
    """What one camera sees of the static scene, per pixel (flattened, P = H * W; a pytree).

    Attributes:
      origin_3: the camera position [m].
      xmat_3x3: the camera orientation (columns: image right, image up, backward).
      dir_Px3: unit ray directions, world frame.
      dist_P: distance to the nearest static hit [m]; inf where the ray hits nothing static.
      rgb_Px3: the static hit's colour, albedo * light_Px3 before rounding (the paper without
        ink); `background_rgb` where nothing is hit.
      paper_P: the static hit is the paper (its colour gets the ink).
      paper_albedo_3: the paper's albedo.
      light_Px3: ambient + lambert * diffuse at the static hit.
      u_P, v_P: the paper hit in fractions of the canvas's rows and columns (0 off the paper).
      half_u_P, half_v_P: unclipped half sizes of the pixel's footprint box on the canvas, same
        units (0 off the paper, or without `canvas_antialias`).
    """

    origin_3: jax.Array
    xmat_3x3: jax.Array
    dir_Px3: jax.Array
    dist_P: jax.Array
    rgb_Px3: jax.Array
    paper_P: jax.Array
    paper_albedo_3: jax.Array
    light_Px3: jax.Array
    u_P: jax.Array
    v_P: jax.Array
    half_u_P: jax.Array
    half_v_P: jax.Array


def _split_geoms(mjx_model: mjx.Model, cfg: render.RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Visible-group geom ids (NumPy) of bodies welded to the world, and of the others."""
    static_G = np.asarray(mjx_model.body_weldid)[np.asarray(mjx_model.geom_bodyid)] == 0
    shown_G = np.asarray(cfg.geomgroup)[
        np.clip(np.asarray(mjx_model.geom_group), 0, mujoco.mjNGROUP - 1)
    ]
    return np.flatnonzero(shown_G & static_G), np.flatnonzero(shown_G & ~static_G)


def _geom_subset(
    mjx_model: mjx.Model, mjx_data: mjx.Data, rgba_Gx4: jax.Array, geoms_K: np.ndarray
) -> tuple[mjx.Model, mjx.Data]:
    """`render.ray_model` and data cut down to geoms geoms_K (ids then index into geoms_K).

    Only the geom fields `mjx.ray` (mujoco-mjx 4.1) and `render.normals` read are cut, so rays test
    only these geoms.
    """
    model = render.ray_model(mjx_model, rgba_Gx4).replace(
        geom_bodyid=np.asarray(mjx_model.geom_bodyid)[geoms_K],
        geom_group=np.asarray(mjx_model.geom_group)[geoms_K],
        geom_type=np.asarray(mjx_model.geom_type)[geoms_K],
        geom_dataid=np.asarray(mjx_model.geom_dataid)[geoms_K],
        geom_matid=jnp.full(geoms_K.shape, -1, jnp.int32),
        geom_size=mjx_model.geom_size[geoms_K],
        geom_rgba=rgba_Gx4[geoms_K],
    )
    data = mjx_data.replace(
        geom_xpos=mjx_data.geom_xpos[geoms_K], geom_xmat=mjx_data.geom_xmat[geoms_K]
    )
    return model, data


def _light_factor(lighting: render.Lighting, n_Px3: jax.Array) -> jax.Array:
    """ambient + lambert * diffuse at unit normals n_Px3 (no shadows). Px3."""
    lambert_P = jnp.maximum(n_Px3 @ -lighting.direction_3, 0.0)
    return lighting.ambient_3 + lambert_P[:, None] * lighting.diffuse_3


def _cast_shade(
    model_K: mjx.Model,
    data_K: mjx.Data,
    lighting: render.Lighting,
    geomgroup: tuple[int, ...],
    origin_3: jax.Array,
    dir_Nx3: jax.Array,
):
    """Nearest hits of rays dir_Nx3 on the model's geoms, shaded without shadows.

    Returns:
      dist_N [m] (0 where nothing is hit), geom_N (-1: none), point_Nx3, light_Nx3 and
      rgb_Nx3 (albedo * light, before rounding).
    """
    if model_K.geom_type.size == 0:
        zeros_Nx3 = jnp.zeros_like(dir_Nx3)
        none_N = jnp.full(dir_Nx3.shape[0], -1)
        return jnp.zeros(dir_Nx3.shape[0]), none_N, zeros_Nx3, zeros_Nx3, zeros_Nx3
    dist_N, geom_N = jax.vmap(lambda v: mjx.ray(model_K, data_K, origin_3, v, geomgroup=geomgroup))(
        dir_Nx3
    )
    gid_N = jnp.maximum(geom_N, 0)
    dist_N = jnp.where(geom_N >= 0, dist_N, 0.0)
    point_Nx3 = origin_3 + dist_N[:, None] * dir_Nx3
    light_Nx3 = _light_factor(lighting, render.normals(model_K, data_K, gid_N, point_Nx3, dir_Nx3))
    return dist_N, geom_N, point_Nx3, light_Nx3, model_K.geom_rgba[gid_N, :3] * light_Nx3


def prepare_static(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    lighting: render.Lighting,
    cam_id: int,
    ids,
    cfg: render.RenderConfig = render.RenderConfig(shadows=False),
) -> StaticView:
    """Ray-casts the static geoms (bodies welded to the world) once, for `render_moving`.

    Valid while the static scene (camera, paper, table), the lighting and `cfg` stay as they
    were: one per seed and episode. Arguments as for `render`; `cfg.shadows` must be off.

    Returns:
      The `StaticView` of camera `cam_id`.

    Raises:
      ConfigError: `cfg.shadows` is on, the camera moves with the arm, or the paper does.
    """
    static_K, moving_M = _split_geoms(mjx_model, cfg)
    cam_body = int(np.asarray(mjx_model.cam_bodyid)[cam_id])
    cam_mode = int(np.asarray(mjx_model.cam_mode)[cam_id])
    fixed_modes = (
        int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED),
        int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK),
    )
    if cfg.shadows:
        raise ConfigError(
            "prepare_static needs RenderConfig(shadows=False): the arm's shadow moves over static pixels"
        )
    if np.asarray(mjx_model.body_weldid)[cam_body] != 0 or cam_mode not in fixed_modes:
        raise ConfigError(
            f"prepare_static: camera {cam_id} moves with the arm; give a fixed camera on a static body"
        )
    if ids.paper_geom in moving_M:
        raise ConfigError(
            f"prepare_static: the paper geom {ids.paper_geom} moves; it must be static"
        )
    origin_3, w_HxWx3, step_row_3, step_col_3 = render.camera_frame(
        mjx_model, mjx_data, cam_id, cfg.height, cfg.width
    )
    rgba_Gx4 = render.effective_rgba(mjx_model)
    model_K, data_K = _geom_subset(mjx_model, mjx_data, rgba_Gx4, static_K)
    geomgroup = tuple(int(g) for g in cfg.geomgroup)
    paper_k = (
        int(np.flatnonzero(static_K == ids.paper_geom)[0]) if ids.paper_geom in static_K else -2
    )

    def trace(w_Px3):
        w_norm_P = jnp.linalg.norm(w_Px3, axis=-1)
        dir_Px3 = w_Px3 / w_norm_P[:, None]
        dist_P, geom_P, point_Px3, light_Px3, rgb_Px3 = _cast_shade(
            model_K, data_K, lighting, geomgroup, origin_3, dir_Px3
        )
        hit_P = geom_P >= 0
        # In canvas fractions (a one-texel canvas): render_moving scales to the canvas it gets.
        footprint = render.footprint(
            mjx_model,
            mjx_data,
            (1, 1),
            ids,
            point_Px3,
            w_Px3,
            dist_P / w_norm_P,
            step_row_3,
            step_col_3,
            cfg.canvas_antialias,
        )
        paper_P = geom_P == paper_k
        return (
            dir_Px3,
            jnp.where(hit_P, dist_P, jnp.inf),
            jnp.where(hit_P[:, None], rgb_Px3, jnp.asarray(cfg.background_rgb)),
            paper_P,
            light_Px3,
            tuple(jnp.where(paper_P, x_P, 0.0) for x_P in footprint),
        )

    w_Px3 = w_HxWx3.reshape(-1, 3)
    dir_Px3, dist_P, rgb_Px3, paper_P, light_Px3, (u_P, v_P, half_u_P, half_v_P) = (
        render.map_chunks(trace, render.ray_batch(cfg, w_Px3.shape[0]), w_Px3)
    )
    return StaticView(
        origin_3=origin_3,
        xmat_3x3=mjx_data.cam_xmat[cam_id],
        dir_Px3=dir_Px3,
        dist_P=dist_P,
        rgb_Px3=rgb_Px3,
        paper_P=paper_P,
        paper_albedo_3=rgba_Gx4[max(ids.paper_geom, 0), :3],
        light_Px3=light_Px3,
        u_P=u_P,
        v_P=v_P,
        half_u_P=half_u_P,
        half_v_P=half_v_P,
    )


CAPSULE_SPHERES = 8
"""Bounding spheres per capsule or cylinder, along its axis, for culling rays."""


def _bounding_spheres(
    mjx_model: mjx.Model, mjx_data: mjx.Data, geoms_K: np.ndarray
) -> tuple[jax.Array, jax.Array]:
    """Spheres that together hold the geoms geoms_K: centre_Sx3 and radius_S [m].

    A capsule or cylinder gets `CAPSULE_SPHERES` spheres along its axis (the pen's one bounding
    sphere covers ten times its pixels); other geoms their `geom_rbound` sphere (planes, rbound
    0, an infinite one).
    """
    g = mujoco.mjtGeom
    gtype_K = np.asarray(mjx_model.geom_type)[geoms_K]
    long_K = np.isin(gtype_K, (int(g.mjGEOM_CAPSULE), int(g.mjGEOM_CYLINDER)))
    round_R, long_L = geoms_K[~long_K], geoms_K[long_K]
    rbound_R = mjx_model.geom_rbound[round_R]
    n = CAPSULE_SPHERES
    radius_L, half_L = mjx_model.geom_size[long_L, 0], mjx_model.geom_size[long_L, 1]
    # Sphere j holds the points within the radius of the j-th of n pieces of the axis.
    along_n = jnp.asarray((2 * np.arange(n) + 1) / n - 1)
    axis_Lx3 = mjx_data.geom_xmat[long_L][:, :, 2]
    centre_Lxnx3 = mjx_data.geom_xpos[long_L][:, None] + (
        half_L[:, None, None] * along_n[None, :, None] * axis_Lx3[:, None]
    )
    centre_Sx3 = jnp.concatenate([mjx_data.geom_xpos[round_R], centre_Lxnx3.reshape(-1, 3)])
    radius_S = jnp.concatenate(
        [jnp.where(rbound_R > 0, rbound_R, jnp.inf), jnp.repeat(radius_L + half_L / n, n)]
    )
    return centre_Sx3, radius_S


def _may_hit_P(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    geoms_K: np.ndarray,
    static: StaticView,
    cam_id: int,
    cfg: render.RenderConfig,
) -> jax.Array:
    """Pixels whose ray may hit a geom of geoms_K: inside a bounding sphere's image box. P.

    A ray (X, Y, -1) of the camera frame that hits a sphere also hits the sphere's shadows on
    the camera's xz and yz planes, discs of the same radius: X and Y lie between the tangents
    from the camera to those discs. Those ranges make a box holding all the sphere's pixels.
    """
    centre_Sx3, radius_S = _bounding_spheres(mjx_model, mjx_data, geoms_K)
    p_Sx3 = (centre_Sx3 - static.origin_3) @ static.xmat_3x3
    depth_S = -p_Sx3[:, 2]
    # A small margin so that float rounding never culls a grazing hit.
    radius_S = radius_S * (1 + 1e-4) + 1e-6

    def tangents(lateral_S):
        """Range (lo_S, hi_S) of X (or Y) over the rays to the sphere in front of the camera."""
        rho_S = jnp.sqrt(jnp.square(lateral_S) + jnp.square(depth_S))
        inside_S = rho_S <= radius_S
        centre_S = jnp.arctan2(lateral_S, depth_S)
        spread_S = jnp.arcsin(jnp.minimum(radius_S / jnp.maximum(rho_S, 1e-12), 1.0))
        lo_S = jnp.tan(jnp.clip(centre_S - spread_S, -np.pi / 2, np.pi / 2))
        hi_S = jnp.tan(jnp.clip(centre_S + spread_S, -np.pi / 2, np.pi / 2))
        lo_S = jnp.where(inside_S, -jnp.inf, lo_S - 1e-6 * (1 + jnp.abs(lo_S)))
        hi_S = jnp.where(inside_S, jnp.inf, hi_S + 1e-6 * (1 + jnp.abs(hi_S)))
        return lo_S, hi_S

    # The pixel centres' X and Y, as in `render.camera_frame`.
    half_h = jnp.tan(jnp.deg2rad(mjx_model.cam_fovy[cam_id]) / 2)
    half_w = half_h * cfg.width / cfg.height
    x_W = (2 * (jnp.arange(cfg.width) + 0.5) / cfg.width - 1) * half_w
    y_H = (1 - 2 * (jnp.arange(cfg.height) + 0.5) / cfg.height) * half_h
    x_lo_S, x_hi_S = tangents(p_Sx3[:, 0])
    y_lo_S, y_hi_S = tangents(p_Sx3[:, 1])
    cols_SxW = (x_W >= x_lo_S[:, None]) & (x_W <= x_hi_S[:, None])
    rows_SxH = (y_H >= y_lo_S[:, None]) & (y_H <= y_hi_S[:, None])
    # Some sphere's box covers both the pixel's row and its column: a small matrix product.
    count_HxW = rows_SxH.astype(jnp.float32).T @ cols_SxW.astype(jnp.float32)
    return (count_HxW > 0.5).reshape(-1)


def render_moving(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    canvas_HxW: jax.Array,
    lighting: render.Lighting,
    static: StaticView,
    cam_id: int,
    ids,
    cfg: render.RenderConfig = render.RenderConfig(shadows=False),
) -> jax.Array:
    """`render` without shadows from `prepare_static`'s view, tracing only the moving geoms.

    Equal to `render(..., cfg)` up to float rounding while `static` matches the static scene,
    lighting and cfg. Only pixels inside the image boxes of the moving geoms' bounding spheres
    are traced; a moving hit nearer than the static one wins, elsewhere the static colour
    shows, with the canvas's ink on the paper. Arguments as for `render`, plus `static`.

    Returns:
      image_HxWx3: uint8 RGB, row 0 at the top.
    """
    _, moving_M = _split_geoms(mjx_model, cfg)
    model_M, data_M = _geom_subset(mjx_model, mjx_data, render.effective_rgba(mjx_model), moving_M)
    geomgroup = tuple(int(g) for g in cfg.geomgroup)
    n_pixels = cfg.height * cfg.width
    chunk = render.ray_batch(cfg, n_pixels)

    def trace(idx_N):
        """Whether a moving hit is nearer than the static one (N), and its colour (Nx3)."""
        dist_N, geom_N, _, _, rgb_Nx3 = _cast_shade(
            model_M, data_M, lighting, geomgroup, static.origin_3, static.dir_Px3[idx_N]
        )
        return (geom_N >= 0) & (dist_N < static.dist_P[idx_N]), rgb_Nx3

    # The rays that may hit a moving geom, packed into chunks, cast until the last candidate
    # (under vmap over seeds: the last of the seed with the most). A lax.cond per chunk of
    # pixels would not save anything under vmap, where it runs both branches.
    may_P = _may_hit_P(mjx_model, mjx_data, moving_M, static, cam_id, cfg)
    n_may = jnp.sum(may_P)
    (idx_Q,) = jnp.nonzero(may_P, size=-(-n_pixels // chunk) * chunk, fill_value=0)

    def body(carry):
        i, wins_P, moving_Px3 = carry
        idx_N = jax.lax.dynamic_slice(idx_Q, (i * chunk,), (chunk,))
        wins_N, rgb_Nx3 = trace(idx_N)
        # Slots past the last candidate write nowhere (an index past the end is dropped).
        slot_N = jnp.where(i * chunk + jnp.arange(chunk) < n_may, idx_N, n_pixels)
        wins_P = wins_P.at[slot_N].set(wins_N, mode="drop")
        moving_Px3 = moving_Px3.at[slot_N].set(rgb_Nx3, mode="drop")
        return i + 1, wins_P, moving_Px3

    _, wins_P, moving_Px3 = jax.lax.while_loop(
        lambda carry: carry[0] * chunk < n_may,
        body,
        (jnp.int32(0), jnp.zeros(n_pixels, bool), jnp.zeros((n_pixels, 3))),
    )

    n_u, n_v = canvas_HxW.shape
    half_u_P, half_v_P = render.clip_halves(
        static.half_u_P * n_u, static.half_v_P * n_v, (n_u, n_v)
    )
    sat = render.summed_area_blocked(canvas_HxW)
    ink_P = render.box_mean(sat, static.u_P * n_u, static.v_P * n_v, half_u_P, half_v_P)
    albedo_3 = static.paper_albedo_3
    inked_Px3 = albedo_3 + ink_P[:, None] * (jnp.asarray(cfg.ink_rgb) - albedo_3)
    static_Px3 = jnp.where(static.paper_P[:, None], inked_Px3 * static.light_Px3, static.rgb_Px3)
    rgb_Px3 = jnp.where(wins_P[:, None], moving_Px3, static_Px3)
    image_Px3 = jnp.round(jnp.clip(rgb_Px3, 0.0, 1.0) * 255).astype(jnp.uint8)
    return image_Px3.reshape(cfg.height, cfg.width, 3)
