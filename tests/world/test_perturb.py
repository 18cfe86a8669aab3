"""Seeded perturbations: determinism, exact nominal at scale 0, linear scaling, the documented
distributions, golden values for seed 0, and their application to an MJX model."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.errors import ConfigError
from calligrax.world import perturb, render

NOMINAL = render.Lighting(
    direction_3=jnp.array([0.28221625, 0.18814418, -0.94072086]),
    diffuse_3=jnp.array([0.8, 0.8, 0.8]),
    ambient_3=jnp.array([0.3, 0.3, 0.3]),
)
sample = jax.jit(perturb.sample_perturbation)
sample_batch = jax.jit(perturb.sample_batch)


def _leaves(pert):
    """Every leaf as numpy, the key as its raw data."""
    pert = dataclasses.replace(pert, noise_key=jax.random.key_data(pert.noise_key))
    return [np.asarray(x) for x in jax.tree.leaves(pert)]


def _light_rotation(direction_N3):
    """(horizontal unit axes, angles [rad]) of the rotations taking the nominal light there.

    The change v' - v of a rotation is perpendicular to its axis; with a horizontal axis that
    fixes the axis as (v' - v) x z. Works on one direction (3,) or a batch (N, 3).
    """
    v = np.asarray(NOMINAL.direction_3, np.float64)
    w = np.asarray(direction_N3, np.float64)
    k = np.cross(w - v, [0.0, 0.0, 1.0])
    k /= np.maximum(np.linalg.norm(k, axis=-1, keepdims=True), 1e-300)
    # The component along the axis is unchanged by the rotation: checks that it is horizontal.
    k_v, k_w = k @ v, np.sum(k * w, axis=-1)
    np.testing.assert_allclose(k_w, k_v, atol=1e-5)
    v_perp, w_perp = v - k * k_v[..., None], w - k * k_w[..., None]
    sin = np.sum(k * np.cross(v_perp, w_perp), axis=-1)
    return k, np.arctan2(sin, np.sum(v_perp * w_perp, axis=-1))


def test_same_seed_same_perturbation_different_seeds_differ():
    a, b, c = (
        sample(7, 1.0, 1.0, NOMINAL),
        sample(7, 1.0, 1.0, NOMINAL),
        sample(8, 1.0, 1.0, NOMINAL),
    )
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)
    random_fields = [
        a.lighting.direction_3,
        a.lighting.diffuse_3,
        a.lighting.ambient_3,
        a.qpos0_offset_7,
        a.paper_offset_3,
        a.camera_pos_offset_3,
        a.camera_rot_3,
        jax.random.key_data(a.noise_key),
    ]
    other_fields = [
        c.lighting.direction_3,
        c.lighting.diffuse_3,
        c.lighting.ambient_3,
        c.qpos0_offset_7,
        c.paper_offset_3,
        c.camera_pos_offset_3,
        c.camera_rot_3,
        jax.random.key_data(c.noise_key),
    ]
    for x, z in zip(random_fields, other_fields):
        assert np.all(np.asarray(x) != np.asarray(z))


@pytest.mark.parametrize("jit", [False, True])
def test_scale_zero_is_exactly_nominal(jit):
    fn = sample if jit else perturb.sample_perturbation
    pert = fn(123, 0.0, 0.0, NOMINAL)
    for got, want in zip(jax.tree.leaves(pert.lighting), jax.tree.leaves(NOMINAL)):
        np.testing.assert_array_equal(got, want)
    for offset in (pert.qpos0_offset_7, pert.paper_offset_3, pert.camera_pos_offset_3):
        np.testing.assert_array_equal(offset, 0.0)
    np.testing.assert_array_equal(pert.camera_rot_3, 0.0)
    # The arm's repeatability stays: nominal episodes of different seeds differ by their noise.
    assert float(pert.tracking_noise_std) == pytest.approx(perturb.TRACKING_NOISE_STD)
    other = fn(124, 0.0, 0.0, NOMINAL)
    assert np.any(jax.random.key_data(other.noise_key) != jax.random.key_data(pert.noise_key))


def test_factors_perturb_only_their_quantities():
    full = sample(7, 1.0, 1.0, NOMINAL)
    height = perturb.sample_perturbation(7, 1.0, 1.0, NOMINAL, ("sheet_height",))
    np.testing.assert_array_equal(height.paper_offset_3[:2], 0.0)
    assert float(height.paper_offset_3[2]) == float(full.paper_offset_3[2]) != 0.0
    for name in ("qpos0_offset_7", "camera_pos_offset_3", "camera_rot_3"):
        np.testing.assert_array_equal(getattr(height, name), 0.0)
    for got, want in zip(jax.tree.leaves(height.lighting), jax.tree.leaves(NOMINAL)):
        np.testing.assert_array_equal(got, want)
    light = perturb.sample_perturbation(7, 1.0, 1.0, NOMINAL, ("light_direction",))
    np.testing.assert_array_equal(light.lighting.direction_3, full.lighting.direction_3)
    np.testing.assert_array_equal(light.lighting.diffuse_3, NOMINAL.diffuse_3)
    everything = perturb.sample_perturbation(7, 1.0, 1.0, NOMINAL, perturb.FACTORS)
    for x, y in zip(_leaves(everything), _leaves(full)):  # (full is jitted: to round-off)
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-12)
    with pytest.raises(
        ConfigError, match="unknown perturbation factor.*choose among light_direction"
    ):
        perturb.sample_perturbation(7, 1.0, 1.0, NOMINAL, ("sheet_tilt",))


def test_scales_scale_along_the_same_direction():
    one, two = sample(5, 1.0, 1.0, NOMINAL), sample(5, 2.0, 2.0, NOMINAL)
    for name in ("qpos0_offset_7", "paper_offset_3", "camera_pos_offset_3", "camera_rot_3"):
        np.testing.assert_allclose(getattr(two, name), 2 * getattr(one, name), rtol=1e-6)
    np.testing.assert_allclose(two.tracking_noise_std, perturb.TRACKING_NOISE_STD, rtol=1e-6)
    axis_one, angle_one = _light_rotation(one.lighting.direction_3)
    axis_two, angle_two = _light_rotation(two.lighting.direction_3)
    np.testing.assert_allclose(axis_two, axis_one, atol=1e-4)
    np.testing.assert_allclose(angle_two, 2 * angle_one, rtol=1e-4)
    assert angle_one > 0
    log_ambient = lambda p: np.log(p.lighting.ambient_3 / NOMINAL.ambient_3)  # noqa: E731
    np.testing.assert_allclose(log_ambient(two), 2 * log_ambient(one), rtol=1e-4)
    # The same seed perturbs the noise key identically at every scale.
    zero = sample(5, 0.0, 0.0, NOMINAL)
    np.testing.assert_array_equal(
        jax.random.key_data(zero.noise_key), jax.random.key_data(one.noise_key)
    )
    # Lighting and pose scales are independent.
    lit_only = sample(5, 1.0, 0.0, NOMINAL)
    np.testing.assert_array_equal(lit_only.lighting.diffuse_3, one.lighting.diffuse_3)
    np.testing.assert_array_equal(lit_only.paper_offset_3, 0.0)


def test_golden_values_seed_0():
    """Computed once (jax 0.10.2, threefry); a change here changes every evaluation seed."""
    pert = sample(0, 1.0, 1.0, NOMINAL)
    golden = {
        "direction_3": [0.7201629281, 0.6732888222, -0.1674741805],
        "diffuse_3": [1.2822872400, 1.1669585705, 0.9990844131],
        "ambient_3": [0.1994230300, 0.1994230300, 0.1994230300],
    }
    for name, want in golden.items():
        np.testing.assert_allclose(getattr(pert.lighting, name), want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(
        pert.qpos0_offset_7,
        [0.0318688564, 0.0159795787, 0.0634382218, 0.0693963319, 0.0493418016, 0.0281097889]
        + [0.0320163779],
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        pert.paper_offset_3, [0.0058174967, -0.0048528695, 0.0002575432], rtol=1e-5
    )
    np.testing.assert_allclose(
        pert.camera_pos_offset_3, [-0.0006259047, -0.0146144088, -0.0089374706], rtol=1e-5
    )
    np.testing.assert_allclose(
        pert.camera_rot_3, [-0.0225446802, -0.0533020496, 0.0223044958], rtol=1e-5
    )
    np.testing.assert_array_equal(jax.random.key_data(pert.noise_key), [823147153, 450340679])


def test_batch_equals_single_seeds():
    seeds = jnp.array([0, 1, 2])
    batch = sample_batch(seeds, 1.0, 0.5, NOMINAL)
    assert batch.qpos0_offset_7.shape == (3, 7) and batch.lighting.direction_3.shape == (3, 3)
    for b, seed in enumerate(seeds):
        single = sample(int(seed), 1.0, 0.5, NOMINAL)
        for x, y in zip(_leaves(single), _leaves(jax.tree.map(lambda z, b=b: z[b], batch))):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)


def test_documented_distributions():
    batch = sample_batch(jnp.arange(4000), 1.0, 1.0, NOMINAL)
    std = lambda x: np.std(np.asarray(x), axis=0)  # noqa: E731
    np.testing.assert_allclose(std(batch.qpos0_offset_7), 0.05, rtol=0.07)
    np.testing.assert_allclose(std(batch.paper_offset_3), [0.005, 0.005, 0.001], rtol=0.07)
    np.testing.assert_allclose(std(batch.camera_pos_offset_3), 0.01, rtol=0.07)
    np.testing.assert_allclose(std(batch.camera_rot_3), np.deg2rad(2.0), rtol=0.07)
    # Half-normal light angle: mean sigma sqrt(2 / pi).
    axes, angles = _light_rotation(batch.lighting.direction_3)
    np.testing.assert_allclose(np.mean(angles), np.deg2rad(25.0) * np.sqrt(2 / np.pi), rtol=0.05)
    # Uniform horizontal axes: the mean axis is near 0.
    assert np.linalg.norm(np.mean(axes, axis=0)) < 0.1
    np.testing.assert_allclose(np.linalg.norm(batch.lighting.direction_3, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(std(np.log(batch.lighting.ambient_3[:, 0] / 0.3)), 0.4, rtol=0.07)
    # Intensity x tint: the tint's luminance is ~1, so the log-luminance spread is ~0.3.
    luminance = np.asarray(batch.lighting.diffuse_3) @ [0.2126, 0.7152, 0.0722] / 0.8
    np.testing.assert_allclose(std(np.log(luminance)), 0.3, rtol=0.1)


def _planck_tint(temperature):
    """Independent reference: linear sRGB of a black body at unit luminance, / that at 6500 K.

    CIE 1931 colour matching functions by the multi-lobe fit of Wyman, Sloan & Shirley (2013).
    """

    def g(lam, mu, s1, s2):
        return np.exp(-0.5 * ((lam - mu) / np.where(lam < mu, s1, s2)) ** 2)

    lam = np.arange(360.0, 831.0)
    xbar = 1.056 * g(lam, 599.8, 37.9, 31.0) + 0.362 * g(lam, 442.0, 16.0, 26.7)
    xbar -= 0.065 * g(lam, 501.1, 20.4, 26.2)
    ybar = 0.821 * g(lam, 568.8, 46.9, 40.5) + 0.286 * g(lam, 530.9, 16.3, 31.1)
    zbar = 1.217 * g(lam, 437.0, 11.8, 36.0) + 0.681 * g(lam, 459.0, 26.0, 13.8)
    xyz_to_rgb = np.array(
        [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]]
    )

    def rgb(t):
        metres = lam * 1e-9
        radiance = 1 / metres**5 / np.expm1(1.4388e-2 / (metres * t))
        xyz = np.array([radiance @ xbar, radiance @ ybar, radiance @ zbar])
        return xyz_to_rgb @ (xyz / xyz[1])

    return rgb(temperature) / rgb(6500.0)


def test_temperature_tint():
    np.testing.assert_array_equal(perturb.temperature_tint(6500.0), [1.0, 1.0, 1.0])
    temperatures = np.linspace(2500.0, 10000.0, 16)
    tints = np.asarray(perturb.temperature_tint(jnp.asarray(temperatures)))
    reference = np.array([_planck_tint(t) for t in temperatures])
    np.testing.assert_allclose(tints, reference, rtol=0.05)
    warm, cool = tints[0], tints[-1]
    assert warm[0] > warm[1] > warm[2] and cool[2] > cool[1] > cool[0]


XML = """
<mujoco>
  <asset><material name="white" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0.25 0 -0.02" material="white"/>
    <body name="paper" pos="0.42 0 0.0005">
      <geom name="paper" type="box" size="0.075 0.075 0.0005" pos="0 0 -0.0005" material="white"/>
    </body>
    <body name="arm"><joint type="hinge"/><geom name="arm" type="capsule" size="0.01 0.05"/></body>
    <camera name="overview" pos="0.29 -0.13 0.184" xyaxes="0 -0.816 -0.578 0.866 -0.289 0.408"/>
  </worldbody>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class Ids:
    paper_body: int
    camera: int


def test_apply_to_model_moves_paper_and_camera():
    model = mujoco.MjModel.from_xml_string(XML)
    ids = Ids(model.body("paper").id, model.camera("overview").id)
    mjx_model = mjx.put_model(model)
    kinematics = jax.jit(render.kinematics)
    apply = jax.jit(perturb.apply_to_model, static_argnums=2)
    data0 = kinematics(mjx_model, mjx.make_data(mjx_model))
    pert = sample(11, 1.0, 2.0, NOMINAL)
    moved = apply(mjx_model, pert, ids)
    data = kinematics(moved, mjx.make_data(mjx_model))
    np.testing.assert_allclose(
        data.xpos[ids.paper_body], data0.xpos[ids.paper_body] + pert.paper_offset_3, atol=1e-7
    )
    np.testing.assert_allclose(
        data.cam_xpos[ids.camera], data0.cam_xpos[ids.camera] + pert.camera_pos_offset_3, atol=1e-7
    )
    # The table (world-body geoms) follows the paper's height, so the sheet stays on it.
    table = model.geom("table").id
    np.testing.assert_allclose(
        data.geom_xpos[table] - data0.geom_xpos[table], [0, 0, pert.paper_offset_3[2]], atol=1e-8
    )
    arm = model.geom("arm").id
    np.testing.assert_array_equal(data.geom_xpos[arm], data0.geom_xpos[arm])
    # The camera turned by the rotation vector, in its own frame: R = R0 exp([rot]).
    rot_3 = np.asarray(pert.camera_rot_3, np.float64)
    angle = np.linalg.norm(rot_3)
    k = rot_3 / angle
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
    np.testing.assert_allclose(
        data.cam_xmat[ids.camera], np.asarray(data0.cam_xmat[ids.camera]) @ rotation, atol=1e-6
    )
    # Scale 0 leaves the model bit for bit.
    same = apply(mjx_model, sample(11, 0.0, 0.0, NOMINAL), ids)
    for got, want in zip(jax.tree.leaves(same), jax.tree.leaves(mjx_model)):
        np.testing.assert_array_equal(got, want)
    # Batched: only the perturbed fields get the batch axis.
    batch = sample_batch(jnp.arange(3), 1.0, 1.0, NOMINAL)
    models = jax.jit(perturb.apply_to_batch, static_argnums=2)(mjx_model, batch, ids)
    assert models.body_pos.shape == (3,) + mjx_model.body_pos.shape
    assert models.cam_quat.shape == (3,) + mjx_model.cam_quat.shape
    assert models.geom_pos.shape == (3,) + mjx_model.geom_pos.shape
    assert models.geom_size.shape == mjx_model.geom_size.shape
    np.testing.assert_allclose(np.linalg.norm(models.cam_quat, axis=-1), 1.0, atol=1e-6)


def test_initial_qpos():
    home = np.array([0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0])
    pert = sample(3, 1.0, 1.0, NOMINAL)
    np.testing.assert_allclose(perturb.initial_qpos(home, pert), home + pert.qpos0_offset_7)
    batch = sample_batch(jnp.arange(3), 1.0, 1.0, NOMINAL)  # the batch size compiled above
    assert perturb.initial_qpos(home, batch).shape == (3, 7)
    np.testing.assert_array_equal(
        perturb.initial_qpos(home, sample(3, 1.0, 0.0, NOMINAL)), home.astype(np.float32)
    )


def test_config_validation():
    assert perturb.PerturbConfig() == perturb.PerturbConfig(1.0, 1.0)
    with pytest.raises(ConfigError, match="lighting_scale"):
        perturb.PerturbConfig(lighting_scale=-1.0)
    with pytest.raises(ConfigError, match="pose_scale"):
        perturb.PerturbConfig(pose_scale=float("nan"))
    with pytest.raises(ConfigError, match=r"pose_scale = 1000000000.0; give a value in \[0, 10\]"):
        perturb.PerturbConfig(pose_scale=1e9)
    assert perturb.PerturbConfig(pose_scale=perturb.MAX_SCALE).pose_scale == 10.0
