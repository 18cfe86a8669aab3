"""The ray-cast camera: geometry against C MuJoCo's projection and renderer, shading by hand,
the ink canvas on the paper, and jit/vmap over seeds."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.errors import ConfigError
from calligrax.world import perturb, render
from calligrax.world import scene as world_scene

# A paper sheet like the real scene's, seen from straight above by `top` (image up = world +x,
# image left = world +y, like the canvas), with one primitive of each kind beside it on the
# table, an invisible material box and a group-3 sphere above the paper.
XML = """
<mujoco model="render_test">
  <visual><headlight ambient="0.3 0.3 0.3" diffuse="0 0 0" specular="0 0 0"/></visual>
  <asset>
    <material name="white" rgba="1 1 1 1"/>
    <material name="grey" rgba="0.5 0.5 0.5 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 2" dir="0.3 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="table" type="box" size="0.6 0.6 0.02" pos="0.3 0 -0.02" material="grey"/>
    <body name="paper" pos="0.42 0 0.0005">
      <geom name="paper" type="box" size="0.075 0.075 0.0005" pos="0 0 -0.0005" material="white"/>
      <geom name="paper_contact" type="plane" size="0.075 0.075 0.01" rgba="1 0 0 0" group="3"/>
    </body>
    <geom name="ball" type="sphere" size="0.012" pos="0.47 0.097 0.03" rgba="0.9 0.2 0.2 1"/>
    <body name="arm" pos="0.38 -0.1 0.03">
      <joint name="hinge" type="hinge" axis="0 0 1"/>
      <geom name="stick" type="capsule" fromto="-0.02 0 0 0.02 0 0" size="0.008"
        rgba="0.2 0.8 0.2 1"/>
    </body>
    <geom name="block" type="box" size="0.012 0.015 0.01" pos="0.52 -0.06 0.01"
      rgba="0.2 0.2 0.9 1"/>
    <geom name="egg" type="ellipsoid" size="0.012 0.008 0.006" pos="0.31 0.05 0.01"
      rgba="0.9 0.9 0.2 1"/>
    <geom name="ghost" type="box" size="0.01 0.01 0.01" pos="0.40 0.03 0.02" material="white"
      rgba="0 0 1 0"/>
    <geom name="hidden" type="sphere" size="0.01" pos="0.44 -0.03 0.02" rgba="0 1 0 1" group="3"/>
    <camera name="top" pos="0.42 0 0.3" xyaxes="0 -1 0 1 0 0"/>
    <camera name="oblique" pos="0.15 -0.25 0.45" xyaxes="0 -0.8742 -0.4856 0.8856 -0.2256 0.406"/>
  </worldbody>
</mujoco>
"""

H = W = 64
CFG = render.RenderConfig(height=H, width=W, shadows=True)
# The light travels along +x and down at 45 deg: shadows fall 1 m along +x per metre of height.
LIGHT = render.Lighting(
    direction_3=jnp.array([1.0, 0.0, -1.0]) / jnp.sqrt(2.0),
    diffuse_3=jnp.array([0.8, 0.8, 0.8]),
    ambient_3=jnp.array([0.3, 0.3, 0.3]),
)


@dataclasses.dataclass(frozen=True)
class Ids:
    paper_body: int
    paper_geom: int
    camera: int


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mjx_model = mjx.put_model(model)
    mjx_data = _kinematics(mjx_model, mjx.put_data(model, data))
    ids = Ids(model.body("paper").id, model.geom("paper").id, model.camera("top").id)
    return model, data, mjx_model, mjx_data, ids


_render = jax.jit(render.render, static_argnames=("cam_id", "ids", "cfg"))
_kinematics = jax.jit(render.kinematics)


def _image(scene, canvas=None, lighting=LIGHT, cfg=CFG):
    _, _, mjx_model, mjx_data, ids = scene
    canvas = jnp.zeros((300, 300)) if canvas is None else canvas
    return np.asarray(_render(mjx_model, mjx_data, canvas, lighting, ids.camera, ids, cfg))


def _project(model, data, cam, point_3, height, width):
    """Pixel (row, col) of a world point: MuJoCo's pinhole from C MuJoCo's camera frame."""
    p_cam = data.cam_xmat[cam].reshape(3, 3).T @ (np.asarray(point_3) - data.cam_xpos[cam])
    f = (height / 2) / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    col = width / 2 + f * p_cam[0] / -p_cam[2] - 0.5
    row = height / 2 - f * p_cam[1] / -p_cam[2] - 0.5
    return row, col


@jax.jit
def _geom_ids(mjx_model, mjx_data):
    """Geom id hit by each pixel's ray of camera 0, 40x72 (-1: none)."""
    origin_3, dirs_HxWx3 = render.camera_rays(mjx_model, mjx_data, 0, 40, 72)
    ray_model = render._ray_model(mjx_model, render.effective_rgba(mjx_model))
    groups = tuple(int(g) for g in CFG.geomgroup)
    cast = jax.vmap(lambda v: mjx.ray(ray_model, mjx_data, origin_3, v, geomgroup=groups))
    return cast(dirs_HxWx3.reshape(-1, 3))[1].reshape(40, 72)


_SEGMENT = textwrap.dedent(
    """
    import sys, numpy as np, mujoco
    model = mujoco.MjModel.from_xml_path(sys.argv[1])
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, 40, 72)
    renderer.enable_segmentation_rendering()
    for cam in ("top", "oblique"):
        renderer.update_scene(data, cam)
        np.save(sys.argv[2] + cam + ".npy", renderer.render()[..., 0])
    """
)


def test_camera_matches_mujoco_renderer(scene, tmp_path):
    """Pixel-by-pixel geom ids vs mujoco.Renderer's segmentation (needs a headless GL)."""
    model, _, mjx_model, mjx_data, _ = scene
    xml = tmp_path / "scene.xml"
    xml.write_text(XML)
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    proc = subprocess.run(
        [sys.executable, "-c", _SEGMENT, str(xml), str(tmp_path / "seg_")],
        env=env,
        capture_output=True,
        timeout=60,
        check=False,
    )
    if proc.returncode != 0:
        pytest.skip(f"no headless GL for mujoco.Renderer: {proc.stderr.decode()[-200:]}")
    for cam in ("top", "oblique"):
        seg = np.load(tmp_path / f"seg_{cam}.npy")
        # Only camera 0 is compiled; move it to the camera under test.
        cam_id = model.camera(cam).id
        moved = mjx_model.replace(
            cam_pos=mjx_model.cam_pos.at[0].set(mjx_model.cam_pos[cam_id]),
            cam_quat=mjx_model.cam_quat.at[0].set(mjx_model.cam_quat[cam_id]),
        )
        ids = np.asarray(_geom_ids(moved, _kinematics(moved, mjx_data)))
        assert set(np.unique(seg)) == set(np.unique(ids)), cam
        assert np.mean(ids == seg) > 0.995, cam  # differences only on silhouette edges


def test_camera_rays_are_mujoco_pinhole(scene):
    model, data, mjx_model, mjx_data, ids = scene
    origin_3, dirs_HxWx3 = jax.jit(render.camera_rays, static_argnums=(2, 3, 4))(
        mjx_model, mjx_data, ids.camera, 6, 10
    )
    np.testing.assert_allclose(origin_3, data.cam_xpos[ids.camera], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(dirs_HxWx3, axis=-1), 1.0, atol=1e-6)
    # Project points along each ray back with the independent pinhole: they land on the pixel.
    for row, col in ((0, 0), (5, 9), (2, 7)):
        point = data.cam_xpos[ids.camera] + 0.2 * np.asarray(dirs_HxWx3[row, col])
        np.testing.assert_allclose(
            _project(model, data, ids.camera, point, 6, 10), (row, col), atol=1e-4
        )


def test_sphere_appears_where_projected(scene):
    model, data, *_ = scene
    image = _image(scene).astype(int)
    red = image[..., 0] > image[..., 1] + 30  # the ball's lit and shaded sides
    rows, cols = np.nonzero(red)
    assert 20 <= rows.size <= 60  # the 24 mm ball spans ~6 px across
    expected = _project(model, data, model.camera("top").id, model.geom("ball").pos, H, W)
    np.testing.assert_allclose((rows.mean(), cols.mean()), expected, atol=0.5)


def test_shading_by_hand(scene):
    """Flat lit table and paper, the shadowed table, and the sphere's lit side."""
    model, data, *_ = scene
    image = _image(scene).astype(int)
    cam = model.camera("top").id
    lit = 0.3 + 0.8 * np.cos(np.pi / 4)  # ambient + diffuse * n.-direction, n = +z
    table_row, table_col = np.round(_project(model, data, cam, [0.33, -0.11, 0.0], H, W))
    paper_row, paper_col = np.round(_project(model, data, cam, [0.40, 0.0, 0.0005], H, W))
    assert tuple(image[int(table_row), int(table_col)]) == (round(0.5 * lit * 255),) * 3
    assert tuple(image[int(paper_row), int(paper_col)]) == (round(1.0 * lit * 255),) * 3
    # The ball's shadow on the table: its centre moved along the light down to z = 0.
    ball = model.geom("ball").pos
    shadow_row, shadow_col = np.round(
        _project(model, data, cam, ball + [ball[2], 0, -ball[2]], H, W)
    )
    assert tuple(image[int(shadow_row), int(shadow_col)]) == (round(0.5 * 0.3 * 255),) * 3
    # The ball is lit from -x (image bottom): its lower half is brighter than its upper half.
    centre_row, centre_col = _project(model, data, cam, ball, H, W)
    c = int(round(centre_col))
    r = int(round(centre_row))
    assert image[r + 2, c, 0] > image[r - 2, c, 0] + 30


def test_shadows_off(scene):
    model, data, *_ = scene
    image = _image(scene, cfg=dataclasses.replace(CFG, shadows=False)).astype(int)
    ball = model.geom("ball").pos
    cam = model.camera("top").id
    row, col = np.round(_project(model, data, cam, ball + [ball[2], 0, -ball[2]], H, W))
    lit = 0.3 + 0.8 * np.cos(np.pi / 4)
    assert tuple(image[int(row), int(col)]) == (round(0.5 * lit * 255),) * 3


def test_invisible_geoms_are_skipped(scene):
    """The alpha-0 box (with a material) and the group-3 sphere above the paper don't show."""
    image = _image(scene).astype(int)
    _, _, _, _, ids = scene
    paper = image[14:50, 14:50]
    assert np.all(paper == paper[0, 0])  # uniform white: no blue box, green ball, nor shadows
    assert ids.paper_geom >= 0


def test_canvas_ink_lands_on_its_texel(scene):
    model, data, *_ = scene
    i, j = 60, 200  # texel centre in the paper frame: x = 0.075 - 60.5 * 0.5 mm, y likewise
    canvas = jnp.zeros((300, 300)).at[i - 4 : i + 5, j - 4 : j + 5].set(1.0)
    image = _image(scene, canvas).astype(int)
    paper_pos = model.body("paper").pos
    texel = paper_pos + [0.075 - (i + 0.5) * 0.0005, 0.075 - (j + 0.5) * 0.0005, 0.0]
    row, col = _project(model, data, model.camera("top").id, texel, H, W)
    darkest = np.unravel_index(np.argmin(image.sum(-1)), (H, W))
    assert abs(darkest[0] - row) <= 0.75 and abs(darkest[1] - col) <= 0.75
    # A 4.5 mm dot on 3.9 mm pixels: the darkest pixel is mostly ink, far from the paper white.
    assert image[darkest].max() < 120
    blank = _image(scene).astype(int)
    changed = np.any(image != blank, axis=-1)
    assert 1 <= changed.sum() <= 9


def test_canvas_orientation_matches_png_convention(scene):
    """Canvas row 0 is the paper's +x edge (image top here), column 0 its +y edge (image left)."""
    canvas = jnp.zeros((300, 300)).at[:30, :30].set(1.0)  # the +x, +y corner
    image = _image(scene, canvas).astype(int)
    dark_rows, dark_cols = np.nonzero(np.any(image != _image(scene), axis=-1))
    assert dark_rows.size > 4
    assert dark_rows.max() < H // 2 and dark_cols.max() < W // 2


def test_summed_area_box_filter():
    canvas = jax.random.uniform(jax.random.key(0), (7, 5))
    sat = render._summed_area(canvas)
    mean = jax.jit(render._box_mean)
    # A whole block of texels: the plain mean.
    np.testing.assert_allclose(mean(sat, 3.0, 2.5, 2.0, 1.5), canvas[1:5, 1:4].mean(), rtol=1e-5)
    # A one-texel box is bilinear interpolation between texel centres.
    u, v = 2.3, 1.8  # between centres (1.5, 1.5), (2.5, 1.5), (1.5, 2.5), (2.5, 2.5)
    fu, fv = u - 1.5, v - 1.5
    c = np.asarray(canvas)
    bilinear = (1 - fu) * ((1 - fv) * c[1, 1] + fv * c[1, 2]) + fu * (
        (1 - fv) * c[2, 1] + fv * c[2, 2]
    )
    np.testing.assert_allclose(mean(sat, u, v, 0.5, 0.5), bilinear, rtol=1e-5)
    np.testing.assert_allclose(mean(sat, 2.5, 1.5, 0.5, 0.5), c[2, 1], rtol=1e-5)


def test_local_normals_by_hand():
    g = mujoco.mjtGeom
    cases = [
        (g.mjGEOM_PLANE, [1, 1, 0], [0.3, -0.2, 0.0], [0, 0, 1]),
        (g.mjGEOM_SPHERE, [0.5, 0, 0], [0.0, -0.5, 0.0], [0, -1, 0]),
        (g.mjGEOM_CAPSULE, [0.1, 0.3, 0], [0.1, 0.0, 0.2], [1, 0, 0]),  # side
        (g.mjGEOM_CAPSULE, [0.1, 0.3, 0], [0.0, 0.0, -0.4], [0, 0, -1]),  # cap pole
        (g.mjGEOM_ELLIPSOID, [2.0, 1.0, 0.5], [0.0, 0.0, 0.5], [0, 0, 1]),
        (g.mjGEOM_ELLIPSOID, [2.0, 1.0, 1.0], [np.sqrt(2), np.sqrt(0.5), 0], [1, 2, 0]),
        (g.mjGEOM_BOX, [0.1, 0.2, 0.3], [0.05, -0.2, 0.1], [0, -1, 0]),
        (g.mjGEOM_CYLINDER, [0.1, 0.3, 0], [0.05, 0.0, 0.3], [0, 0, 1]),
        (g.mjGEOM_MESH, [1, 1, 1], [1, 0, 0], [0, 0, 0]),
    ]
    normal = jax.jit(render._local_normal)
    for gtype, size, point, expected in cases:
        n = np.asarray(normal(int(gtype), jnp.asarray(size, float), jnp.asarray(point, float)))
        norm = np.linalg.norm(expected)
        if norm == 0:
            np.testing.assert_array_equal(n, 0.0)
        else:
            np.testing.assert_allclose(n / np.linalg.norm(n), np.array(expected) / norm, atol=1e-6)


def test_lighting_changes_pixels(scene):
    base = _image(scene).astype(int)
    brighter = _image(scene, lighting=dataclasses.replace(LIGHT, diffuse_3=LIGHT.diffuse_3 * 1.1))
    assert np.all(brighter.astype(int) >= base) and np.mean(brighter > base) > 0.5
    tilted = dataclasses.replace(LIGHT, direction_3=jnp.array([0.0, 0.6, -0.8]))
    moved = _image(scene, lighting=tilted).astype(int)
    assert np.mean(np.any(moved != base, axis=-1)) > 0.5  # 0.8 vs 0.707 on the flat surfaces


def test_jit_vmap_over_seeds_equals_unbatched(scene):
    """Batch of 2 seeds: models (in_axes on body_pos, cam_pos, cam_quat), data, canvas, light."""
    model, _, mjx_model, mjx_data, ids = scene
    nominal = render.nominal_lighting(model)
    perts = jax.jit(perturb.sample_batch)(jnp.array([3, 4]), 1.0, 3.0, nominal)
    models = jax.jit(perturb.apply_to_batch, static_argnums=2)(mjx_model, perts, ids)
    apply = jax.jit(perturb.apply_to_model, static_argnums=2)
    canvas_BxHxW = jnp.zeros((2, 300, 300)).at[0, 100:120, 50:250].set(1.0)
    canvas_BxHxW = canvas_BxHxW.at[1, 150:250, 140:160].set(0.7)
    singles = []
    for b, hinge in enumerate((0.0, 0.7)):
        pert = jax.tree.map(lambda x, b=b: x[b], perts)
        m = apply(mjx_model, pert, ids)
        d = _kinematics(m, mjx_data.replace(qpos=jnp.array([hinge])))
        singles.append((m, d, pert.lighting))
    datas = jax.tree.map(lambda *x: np.stack(x), *[d for _, d, _ in singles])

    batched = jax.jit(
        jax.vmap(
            lambda m, d, c, light: render.render(m, d, c, light, ids.camera, ids, CFG),
            in_axes=(perturb.model_axes(mjx_model), 0, 0, 0),
        )
    )
    images = np.asarray(batched(models, datas, canvas_BxHxW, perts.lighting))
    assert images.shape == (2, H, W, 3) and images.dtype == np.uint8
    for b, (m, d, light) in enumerate(singles):
        expected = np.asarray(_render(m, d, canvas_BxHxW[b], light, ids.camera, ids, CFG))
        diff = np.abs(images[b].astype(int) - expected)
        assert diff.max() <= 1 and np.mean(diff > 0) < 0.01
    assert np.mean(images[0] != images[1]) > 0.1


def test_ray_batches_agree(scene):
    """Chunks of rays with a padded last chunk (3000 + 1096 of 4096) give the default image."""
    assert render._ray_batch(CFG, H * W) == render.CPU_RAY_BATCH  # 32 chunks, none padded
    canvas = jnp.zeros((300, 300)).at[40:260, 140:160].set(1.0)
    padded = _image(scene, canvas, cfg=dataclasses.replace(CFG, ray_batch=3000))
    np.testing.assert_array_equal(padded, _image(scene, canvas))
    assert len(np.unique(padded.reshape(-1, 3), axis=0)) > 5


def test_no_material_model_renders():
    """mjx.ray alone fails on a model without materials; render does not."""
    xml = """<mujoco><worldbody><body><freejoint/><geom type="sphere" size="0.1" rgba="1 0 0 1"/>
      </body><camera name="c" pos="0 0 1"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nmat == 0
    mjx_model = mjx.put_model(model)
    mjx_data = jax.jit(render.kinematics)(mjx_model, mjx.make_data(mjx_model))
    ids = Ids(paper_body=0, paper_geom=-1, camera=0)
    cfg = render.RenderConfig(height=8, width=8, shadows=False)
    image = np.asarray(_render(mjx_model, mjx_data, jnp.zeros((4, 4)), LIGHT, 0, ids, cfg))
    assert image[4, 4, 0] > 0 and image[4, 4, 1] == 0  # the red ball in the middle
    assert tuple(image[0, 0]) == tuple(round(c * 255) for c in cfg.background_rgb)


def test_nominal_lighting(scene):
    model = scene[0]
    light = render.nominal_lighting(model)
    direction = np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0])
    np.testing.assert_allclose(light.direction_3, direction, atol=1e-6)
    np.testing.assert_allclose(light.diffuse_3, [0.8, 0.8, 0.8])
    np.testing.assert_allclose(light.ambient_3, [0.3, 0.3, 0.3])  # headlight + light (0)
    with pytest.raises(ConfigError, match="moon"):
        render.nominal_lighting(model, "moon")


def test_config_validation():
    with pytest.raises(ConfigError):
        render.RenderConfig(height=0)
    with pytest.raises(ConfigError):
        render.RenderConfig(geomgroup=(True, True))
    with pytest.raises(ConfigError):
        render.RenderConfig(ink_rgb=(2.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="ray_batch"):
        render.RenderConfig(ray_batch=0)


def _pen_to(model, data, ids, target_3):
    """Moves data.qpos so the pen tip is at target_3 (damped least squares, C MuJoCo)."""
    jac = np.zeros((3, model.nv))
    for _ in range(100):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = target_3 - data.site_xpos[ids.tip_site]
        mujoco.mj_jacSite(model, data, jac, None, ids.tip_site)
        data.qpos[:] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), err)
    assert np.linalg.norm(err) < 1e-3


@pytest.mark.slow
def test_real_scene_shows_paper_ink_and_pen():
    model = world_scene.load_model()
    ids = world_scene.scene_ids(model)
    data = mujoco.MjData(model)
    world_scene.reset_home(model, data)
    mjx_model = mjx.put_model(model)
    light = render.nominal_lighting(model)
    canvas = jnp.zeros((300, 300)).at[100:200, 146:154].set(1.0)  # a 4 mm wide line
    # Without shadows, so that the arm's shadow does not darken the sheet.
    cfg = dataclasses.replace(CFG, shadows=False)

    def image_at(qpos, canvas=canvas):
        d = _kinematics(mjx_model, mjx.put_data(model, data).replace(qpos=qpos))
        return np.asarray(_render(mjx_model, d, canvas, light, ids.camera, ids, cfg)).astype(int)

    home = image_at(jnp.asarray(data.qpos))
    assert np.all(home > 200, axis=-1).mean() > 0.1  # the white sheet
    # The ink line on it (the arm is out of view at home); area filtering makes it grey.
    blank = image_at(jnp.asarray(data.qpos), jnp.zeros((300, 300)))
    assert np.sum(np.any(home < blank - 60, axis=-1)) >= 10
    dark = np.all(home < 60, axis=-1)
    # Pen down at the paper centre.
    _pen_to(model, data, ids, world_scene.PAPER_CENTER + [0.0, 0.0, 0.002])
    pen = image_at(jnp.asarray(data.qpos))
    assert np.sum(np.all(pen < 60, axis=-1) & ~dark) > 10  # the dark pen barrel


FLAT = dataclasses.replace(CFG, shadows=False)  # what the engine renders
_prepare = jax.jit(render.prepare_static, static_argnames=("cam_id", "ids", "cfg"))
_render_moving = jax.jit(render.render_moving, static_argnames=("cam_id", "ids", "cfg"))


def _random_canvas(key, shape=(300, 300)):
    """Ink of random strength on about 30 % of the texels."""
    key_mask, key_value = jax.random.split(key)
    mask = jax.random.uniform(key_mask, shape) > 0.7
    return jnp.where(mask, jax.random.uniform(key_value, shape), 0.0)


def test_render_moving_equals_render(scene):
    """The stick at three hinge angles for two perturbed seeds, on a random canvas."""
    model, _, mjx_model, mjx_data, ids = scene
    perts = jax.jit(perturb.sample_batch)(jnp.array([5, 6]), 1.0, 1.0, LIGHT)
    apply = jax.jit(perturb.apply_to_model, static_argnums=2)
    canvas = _random_canvas(jax.random.key(0))
    diffs, images = [], []
    for b in range(2):
        pert = jax.tree.map(lambda x, b=b: x[b], perts)
        m = apply(mjx_model, pert, ids)
        static = _prepare(m, _kinematics(m, mjx_data), pert.lighting, ids.camera, ids, FLAT)
        for hinge in (0.0, 0.8, 2.0):
            d = _kinematics(m, mjx_data.replace(qpos=jnp.array([hinge])))
            expected = np.asarray(_render(m, d, canvas, pert.lighting, ids.camera, ids, FLAT))
            image = _render_moving(m, d, canvas, pert.lighting, static, ids.camera, ids, FLAT)
            images.append(np.asarray(image))
            diffs.append(np.abs(images[-1].astype(int) - expected))
    diff_NxHxWx3 = np.stack(diffs)
    assert images[0].shape == (H, W, 3) and images[0].dtype == np.uint8
    assert diff_NxHxWx3.max() <= 1
    assert np.mean(np.any(diff_NxHxWx3 > 0, axis=-1)) < 0.01
    assert np.mean(images[0] != images[1]) > 0.001  # the stick moved


def test_summed_area_blocked_equals_cumsum():
    canvas = np.random.default_rng(1).uniform(size=(300, 300)).astype(np.float32)
    blocked = jax.jit(render._summed_area_blocked)
    for shape in ((300, 300), (41, 23)):  # whole blocks, and blocks with padding
        c = canvas[: shape[0], : shape[1]]
        expected = np.pad(np.cumsum(np.cumsum(c, 0, np.float64), 1), ((1, 0), (1, 0)))
        np.testing.assert_allclose(blocked(c), expected, rtol=1e-6, atol=1e-4)


def test_prepare_static_refuses_moving_views(scene):
    _, _, mjx_model, mjx_data, ids = scene
    with pytest.raises(ConfigError, match="shadows"):
        render.prepare_static(mjx_model, mjx_data, LIGHT, ids.camera, ids, CFG)
    xml = """<mujoco><worldbody><body><joint type="hinge"/><geom size="0.1"/>
      <camera name="wrist"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    mjx_model = mjx.put_model(model)
    with pytest.raises(ConfigError, match="camera 0 moves"):
        render.prepare_static(mjx_model, mjx.make_data(mjx_model), LIGHT, 0, ids, FLAT)


@pytest.mark.slow
def test_render_moving_equals_render_real_scene():
    """8 seeds vmapped as in the engine, 4 nominal and 4 perturbed: the arm near home on the
    even ones, the pen anywhere over the paper on the odd ones; random canvases."""
    model = world_scene.load_model()
    ids = world_scene.scene_ids(model)
    mjx_model = mjx.put_model(model)
    cfg = render.RenderConfig(shadows=False)
    rng = np.random.default_rng(0)
    sample = jax.jit(perturb.sample_batch)
    nominal = render.nominal_lighting(model)
    perts = jax.tree.map(
        lambda *x: jnp.concatenate(x),
        sample(jnp.arange(4), 0.0, 0.0, nominal),
        sample(jnp.arange(4, 8), 1.0, 1.0, nominal),
    )
    models = jax.jit(perturb.apply_to_batch, static_argnums=2)(mjx_model, perts, ids)
    qpos_Bx7 = np.array(perturb.initial_qpos(world_scene.HOME_QPOS, perts))
    qpos_Bx7[::2] += rng.normal(0.0, 0.1, (4, 7))
    data = mujoco.MjData(model)
    for b in range(1, 8, 2):  # the pen tip up to 5 cm off the paper centre, 2 cm above it
        offset_3 = np.r_[rng.uniform(-0.05, 0.05, 2), rng.uniform(0.0, 0.02)]
        data.qpos[:7], data.qpos[7] = world_scene.HOME_QPOS, 0.0
        _pen_to(model, data, ids, world_scene.PAPER_CENTER + offset_3)
        qpos_Bx7[b] = data.qpos[:7]
    axes = perturb.model_axes(mjx_model)
    data0 = mjx.make_data(mjx_model)
    datas = jax.jit(
        jax.vmap(
            lambda m, q: render.kinematics(m, data0.replace(qpos=jnp.append(q, 0.0))),
            in_axes=(axes, 0),
        )
    )(models, jnp.asarray(qpos_Bx7, jnp.float32))
    canvas_BxHxW = jax.vmap(_random_canvas)(jax.random.split(jax.random.key(2), 8))
    reference = jax.jit(
        jax.vmap(
            lambda m, d, c, light: render.render(m, d, c, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0, 0),
        )
    )
    statics = jax.jit(
        jax.vmap(
            lambda m, d, light: render.prepare_static(m, d, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0),
        )
    )(models, datas, perts.lighting)
    moving = jax.jit(
        jax.vmap(
            lambda m, d, c, light, s: render.render_moving(m, d, c, light, s, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0, 0, 0),
        )
    )
    expected = np.asarray(reference(models, datas, canvas_BxHxW, perts.lighting)).astype(int)
    images = np.asarray(moving(models, datas, canvas_BxHxW, perts.lighting, statics))
    diff_BxHxWx3 = np.abs(images.astype(int) - expected)
    assert diff_BxHxWx3.max() <= 1
    assert np.mean(np.any(diff_BxHxWx3 > 0, axis=-1)) < 0.01
    # The pen is in view where it writes: dark pixels that no static pixel has.
    static_rgb = np.asarray(statics.rgb_Px3).reshape(8, 64, 64, 3)
    pen = np.all(images[1::2] < 60, axis=-1) & np.all(static_rgb[1::2] > 0.3, axis=-1)
    assert np.all(pen.sum(axis=(1, 2)) > 10)
