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
from render_scene import CFG, LIGHT, XML, H, Ids, W, jit_kinematics, jit_render, load_scene, pen_to

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.errors import ConfigError
from calligrax.world import perturb, render
from calligrax.world import scene as world_scene


@pytest.fixture(scope="module")
def scene():
    return load_scene()


def _image(scene, canvas=None, lighting=LIGHT, cfg=CFG):
    _, _, mjx_model, mjx_data, ids = scene
    canvas = jnp.zeros((300, 300)) if canvas is None else canvas
    return np.asarray(jit_render(mjx_model, mjx_data, canvas, lighting, ids.camera, ids, cfg))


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
    ray_model = render.ray_model(mjx_model, render.effective_rgba(mjx_model))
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
        ids = np.asarray(_geom_ids(moved, jit_kinematics(moved, mjx_data)))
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
    mean = jax.jit(render.box_mean)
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
        d = jit_kinematics(m, mjx_data.replace(qpos=jnp.array([hinge])))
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
        expected = np.asarray(jit_render(m, d, canvas_BxHxW[b], light, ids.camera, ids, CFG))
        diff = np.abs(images[b].astype(int) - expected)
        assert diff.max() <= 1 and np.mean(diff > 0) < 0.01
    assert np.mean(images[0] != images[1]) > 0.1


def test_ray_batches_agree(scene):
    """Chunks of rays with a padded last chunk (3000 + 1096 of 4096) give the default image."""
    assert render.ray_batch(CFG, H * W) == render.CPU_RAY_BATCH  # 32 chunks, none padded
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
    image = np.asarray(jit_render(mjx_model, mjx_data, jnp.zeros((4, 4)), LIGHT, 0, ids, cfg))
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
        d = jit_kinematics(mjx_model, mjx.put_data(model, data).replace(qpos=qpos))
        return np.asarray(jit_render(mjx_model, d, canvas, light, ids.camera, ids, cfg)).astype(int)

    home = image_at(jnp.asarray(data.qpos))
    assert np.all(home > 200, axis=-1).mean() > 0.1  # the white sheet
    # The ink line on it (the arm is out of view at home); area filtering makes it grey.
    blank = image_at(jnp.asarray(data.qpos), jnp.zeros((300, 300)))
    assert np.sum(np.any(home < blank - 60, axis=-1)) >= 10
    dark = np.all(home < 60, axis=-1)
    # Pen down at the paper centre.
    pen_to(model, data, ids, world_scene.PAPER_CENTER + [0.0, 0.0, 0.002])
    pen = image_at(jnp.asarray(data.qpos))
    assert np.sum(np.all(pen < 60, axis=-1) & ~dark) > 10  # the dark pen barrel


def test_summed_area_blocked_equals_cumsum():
    canvas = np.random.default_rng(1).uniform(size=(300, 300)).astype(np.float32)
    blocked = jax.jit(render.summed_area_blocked)
    for shape in ((300, 300), (41, 23)):  # whole blocks, and blocks with padding
        c = canvas[: shape[0], : shape[1]]
        expected = np.pad(np.cumsum(np.cumsum(c, 0, np.float64), 1), ((1, 0), (1, 0)))
        np.testing.assert_allclose(blocked(c), expected, rtol=1e-6, atol=1e-4)
