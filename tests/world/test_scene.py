"""Tests of our xArm7 + pen MJCF (assets/xarm7) and calligrax.world.scene.

References are independent of the XML: UFACTORY's modified-DH table for the kinematics, the
published inertial/joint/actuator tables (xarm7 facts, transcribed below) for the dynamics,
and a pinhole projection written here for the camera.
"""

from __future__ import annotations

import copy

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.errors import CalligraxError
from calligrax.world import scene

# UFACTORY modified (Craig) DH for the xArm7, per joint (d, alpha, a) in m / rad:
# T_i = Rx(alpha) Tx(a) Rz(theta_i) Tz(d); all theta offsets 0.
_MDH = (
    (0.267, 0.0, 0.0),
    (0.0, -np.pi / 2, 0.0),
    (0.293, np.pi / 2, 0.0),
    (0.0, np.pi / 2, 0.0525),
    (0.3425, np.pi / 2, 0.0775),
    (0.0, np.pi / 2, 0.0),
    (0.097, -np.pi / 2, 0.076),
)
_RANGES = (
    (-6.28319, 6.28319),
    (-2.059, 2.0944),
    (-6.28319, 6.28319),
    (-0.19198, 3.927),
    (-6.28319, 6.28319),
    (-1.69297, 3.14159),
    (-6.28319, 6.28319),
)
_DAMPING = (10, 10, 5, 5, 5, 2, 2)
_KP = (1500, 1500, 1000, 1000, 1000, 800, 800)
_KV = (150, 150, 100, 100, 100, 80, 80)
_FORCE = (50, 50, 30, 30, 30, 20, 20)
# body: mass [kg], CoM [m], principal moments [kg m^2]
_INERTIALS = {
    "link_base": (0.88556, (-0.021131, -0.0016302, 0.056488), (0.00382023, 0.00335282, 0.00167725)),
    "link1": (2.382, (-0.0002, 0.02905, -0.01233), (0.00569127, 0.00533384, 0.00293865)),
    "link2": (1.869, (0.00022, -0.12856, 0.01735), (0.00959898, 0.00937717, 0.00201315)),
    "link3": (1.6383, (0.0466, -0.02463, -0.00768), (0.00351721, 0.00294089, 0.00195868)),
    "link4": (1.7269, (0.07047, -0.11575, 0.012), (0.00657137, 0.00647948, 0.00186763)),
    "link5": (1.3203, (-0.00032, 0.01604, -0.026), (0.00534729, 0.00499076, 0.0013489)),
    "link6": (1.325, (0.06469, 0.03278, 0.02141), (0.00245421, 0.00221646, 0.00107273)),
    "link7": (0.17, (0.0, -0.00677, -0.01098), (0.000132176, 9.3e-05, 5.85236e-05)),
}
# Body-frame inertia tensors (Ixx Iyy Izz Ixy Ixz Iyz) from the xarm_ros URDF/YAML: an
# independent check of the principal-axes quats in the XML.
_FULL_INERTIA = {
    "link_base": (0.0030595, 0.0037783, 0.0020125, 0.00012259, -0.00062705, 0.00027023),
    "link1": (0.0056905, 0.0049566, 0.003316654, -1.579e-05, 5.125e-06, -0.000873378),
    "link2": (0.0095989, 0.00382472, 0.007565669, 1.541e-06, 5.56e-06, -0.00317156),
    "link3": (0.00310955, 0.00264483, 0.0026624, 0.00030837, -0.00058453, 0.000338893),
    "link4": (0.005889, 0.00359703, 0.00543244, 0.00137112, 0.00088143, -0.001762155),
    "link5": (0.00534665, 0.0049779, 0.0013624, 1.5117e-05, -3.69e-07, -0.00022132),
    "link6": (0.0014745, 0.0019037, 0.0023652, -0.000488, 0.0002953, 0.00014749),
    "link7": (9.3e-05, 5.87e-05, 0.000132, 0.0, 0.0, -3.6e-06),
}
_IMAGE_SIZE = 64


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return scene.load_model()


@pytest.fixture(scope="module")
def ids(model: mujoco.MjModel) -> scene.SceneIds:
    return scene.scene_ids(model)


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = (x, y, z)
    return out


def _mdh_flange(q_7: np.ndarray) -> np.ndarray:
    """T_world_flange (4x4) from the modified-DH table, base at the world origin."""
    T_world_flange = np.eye(4)
    for (d, alpha, a), theta in zip(_MDH, q_7, strict=True):
        T_world_flange = (
            T_world_flange @ _rx(alpha) @ _trans(a, 0, 0) @ _rz(theta) @ _trans(0, 0, d)
        )
    return T_world_flange


def _rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def _forward(model: mujoco.MjModel, q_7: np.ndarray) -> mujoco.MjData:
    """Data at arm joints q_7 with the pen's slide relaxed (0)."""
    data = mujoco.MjData(model)
    data.qpos[:7] = q_7
    mujoco.mj_forward(model, data)
    return data


def _ik_tip_down(
    model: mujoco.MjModel, ids: scene.SceneIds, tip_xyz: np.ndarray, q0_7: np.ndarray
) -> np.ndarray:
    """Damped least squares: pen tip at `tip_xyz` [m], tip site frame = world frame."""
    data = mujoco.MjData(model)
    data.qpos[:7] = q0_7
    jac_pos, jac_rot = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(100):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        R_world_tip = data.site_xmat[ids.tip_site].reshape(3, 3)
        err_rot = 0.5 * sum(np.cross(R_world_tip[:, k], np.eye(3)[:, k]) for k in range(3))
        err_6 = np.concatenate([tip_xyz - data.site_xpos[ids.tip_site], err_rot])
        if np.linalg.norm(err_6) < 1e-10:
            break
        mujoco.mj_jacSite(model, data, jac_pos, jac_rot, ids.tip_site)
        jac_6xn = np.vstack([jac_pos, jac_rot])[:, :7]  # the arm's columns (the slide's are 0)
        dq = jac_6xn.T @ np.linalg.solve(jac_6xn @ jac_6xn.T + 1e-9 * np.eye(6), err_6)
        # The arm is redundant: pull the null space toward home so the pose stays home-like.
        null = np.eye(7) - np.linalg.pinv(jac_6xn) @ jac_6xn
        data.qpos[:7] += dq + null @ (0.1 * (scene.HOME_QPOS - data.qpos[:7]))
    return data.qpos[:7].copy()


def _camera_pixels(
    model: mujoco.MjModel, data: mujoco.MjData, cam: int, points_Nx3: np.ndarray
) -> np.ndarray:
    """Pinhole projection into the square image: (col, row) per point, row 0 at the top."""
    focal = (_IMAGE_SIZE / 2) / np.tan(np.radians(model.cam_fovy[cam]) / 2)
    R_world_cam = data.cam_xmat[cam].reshape(3, 3)
    p_cam_Nx3 = (points_Nx3 - data.cam_xpos[cam]) @ R_world_cam
    assert np.all(p_cam_Nx3[:, 2] < 0), "points behind the camera"  # cameras look along -z
    col = _IMAGE_SIZE / 2 + focal * p_cam_Nx3[:, 0] / -p_cam_Nx3[:, 2]
    row = _IMAGE_SIZE / 2 - focal * p_cam_Nx3[:, 1] / -p_cam_Nx3[:, 2]
    return np.stack([col, row], axis=1)


def _settled_depth(
    model: mujoco.MjModel, ids: scene.SceneIds, q_start_7: np.ndarray, q_target_7: np.ndarray
) -> float:
    """Depth [m] of the tip below the paper top after 0.8 s of servoing to q_target."""
    data = _forward(model, q_start_7)
    data.ctrl[:] = q_target_7
    for _ in range(400):
        mujoco.mj_step(model, data)
    return float(scene.PAPER_CENTER[2] - data.site_xpos[ids.tip_site][2])


def test_fk_matches_modified_dh(model, ids):
    rng = np.random.default_rng(0)
    lo, hi = np.array(_RANGES).T
    configs = [scene.HOME_QPOS] + [rng.uniform(lo, hi) for _ in range(20)]
    for q_7 in configs:
        data = _forward(model, q_7)
        T_world_flange = _mdh_flange(q_7)
        np.testing.assert_allclose(
            data.site_xpos[ids.flange_site], T_world_flange[:3, 3], atol=1e-3
        )
        R_world_flange = data.site_xmat[ids.flange_site].reshape(3, 3)
        assert _rotation_angle_deg(R_world_flange, T_world_flange[:3, :3]) < 0.1
        np.testing.assert_allclose(
            data.xpos[model.body("link7").id], T_world_flange[:3, 3], atol=1e-12
        )


def test_home_flange_and_zero_pose(model, ids):
    # Facts: flange (0.39992, 0, 0.51981) with the base on a 0.12 m pedestal; ours is at z = 0.
    data = _forward(model, scene.HOME_QPOS)
    np.testing.assert_allclose(data.site_xpos[ids.flange_site], [0.39992, 0, 0.39981], atol=2e-5)
    data = _forward(model, np.zeros(7))
    np.testing.assert_allclose(data.site_xpos[ids.flange_site], [0.206, 0, 0.1205], atol=1e-9)
    np.testing.assert_allclose(
        data.site_xmat[ids.flange_site].reshape(3, 3), np.diag([1.0, -1, -1]), atol=1e-9
    )


def test_inertials_match_facts(model):
    for body, (mass, com, diag) in _INERTIALS.items():
        b = model.body(body).id
        assert model.body_mass[b] == pytest.approx(mass, rel=1e-9)
        np.testing.assert_allclose(model.body_ipos[b], com, atol=1e-12)
        np.testing.assert_allclose(model.body_inertia[b], diag, rtol=1e-9)
        R_body_principal = np.zeros(9)
        mujoco.mju_quat2Mat(R_body_principal, model.body_iquat[b])
        R_body_principal = R_body_principal.reshape(3, 3)
        inertia_3x3 = R_body_principal @ np.diag(model.body_inertia[b]) @ R_body_principal.T
        xx, yy, zz, xy, xz, yz = _FULL_INERTIA[body]
        expected_3x3 = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        # The URDF tensors are printed to ~5 significant digits.
        np.testing.assert_allclose(
            inertia_3x3, expected_3x3, atol=1e-4 * np.abs(expected_3x3).max()
        )
    arm_mass = sum(model.body_mass[model.body(b).id] for b in _INERTIALS)
    assert arm_mass == pytest.approx(11.31706, abs=1e-5)
    assert model.body_subtreemass[model.body("pen_holder").id] == pytest.approx(0.02)
    assert model.body_mass[model.body("pen").id] == pytest.approx(0.01)  # what slides
    for body in [*list(_INERTIALS)[1:], "pen"]:
        assert model.body_gravcomp[model.body(body).id] == 1.0


def test_joints_match_facts(model, ids):
    for j, name in enumerate(scene.ARM_JOINTS):
        jnt = model.joint(name)
        assert jnt.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        assert jnt.limited[0]
        np.testing.assert_allclose(jnt.range, _RANGES[j])
        np.testing.assert_allclose(jnt.axis, [0, 0, 1])
        dof = ids.dof_adr[j]
        assert model.dof_damping[dof] == _DAMPING[j]
        assert model.dof_frictionloss[dof] == 1.0
        assert model.dof_armature[dof] == pytest.approx(0.1)
    assert ids.qpos_adr == tuple(range(7)) and model.nq == 8 and model.nv == 8
    slide = model.joint(scene.PEN_SLIDE_JOINT)
    assert slide.type[0] == mujoco.mjtJoint.mjJNT_SLIDE and ids.slide_qpos_adr == 7
    np.testing.assert_allclose(slide.range, [0.0, 0.006])
    assert model.jnt_stiffness[slide.id] == scene.PEN_STIFFNESS == 250.0
    assert model.dof_damping[7] == 4.5 and model.dof_frictionloss[7] == 0.0


def test_actuators_are_pd_servos(model):
    assert model.nu == 7
    for i, name in enumerate(scene.ARM_ACTUATORS):
        act = model.actuator(name)
        assert act.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT
        assert act.trnid[0] == model.joint(scene.ARM_JOINTS[i]).id
        assert act.gaintype[0] == mujoco.mjtGain.mjGAIN_FIXED
        assert act.biastype[0] == mujoco.mjtBias.mjBIAS_AFFINE
        assert act.gainprm[0] == _KP[i]
        np.testing.assert_array_equal(act.biasprm[:3], [0, -_KP[i], -_KV[i]])
        assert act.forcelimited[0] and act.ctrllimited[0]
        np.testing.assert_array_equal(act.forcerange, [-_FORCE[i], _FORCE[i]])
        np.testing.assert_allclose(act.ctrlrange, _RANGES[i])


def test_options_and_keyframe(model):
    assert model.opt.timestep == 0.002
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.iterations == 10 and model.opt.ls_iterations == 10
    key = model.key(scene.HOME_KEY)
    np.testing.assert_allclose(key.qpos, [*scene.HOME_QPOS, 0.0])
    np.testing.assert_allclose(key.ctrl, scene.HOME_QPOS)


def test_only_pen_tip_and_paper_plane_can_collide(model, ids):
    colliding = {
        g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]
    }
    assert colliding == {ids.pen_tip_geom, ids.paper_contact_geom}
    assert model.geom_type[ids.paper_contact_geom] == mujoco.mjtGeom.mjGEOM_PLANE
    assert model.geom_rgba[ids.paper_contact_geom, 3] == 0
    assert model.geom_matid[ids.paper_contact_geom] == -1
    # mjx.ray has no cylinder; every geom must be a type it can cast against.
    ray_types = {
        mujoco.mjtGeom.mjGEOM_PLANE,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_BOX,
    }
    assert set(model.geom_type.tolist()) <= ray_types
    assert model.nmat >= 1


def test_no_contacts_at_home(model):
    data = mujoco.MjData(model)
    scene.reset_home(model, data)
    assert data.ncon == 0
    np.testing.assert_allclose(data.ctrl, scene.HOME_QPOS)


def test_pen_tip_site_frame(model, ids):
    rng = np.random.default_rng(1)
    lo, hi = np.array(_RANGES).T
    for q_7 in [scene.HOME_QPOS] + [rng.uniform(lo, hi) for _ in range(5)]:
        data = _forward(model, q_7)
        R_world_flange = data.site_xmat[ids.flange_site].reshape(3, 3)
        expected_tip = data.site_xpos[ids.flange_site] + scene.PEN_LENGTH * R_world_flange[:, 2]
        np.testing.assert_allclose(data.site_xpos[ids.tip_site], expected_tip, atol=1e-12)
        # Rx(180 deg): tip x = flange x, tip z = -flange z.
        np.testing.assert_allclose(
            data.site_xmat[ids.tip_site].reshape(3, 3),
            R_world_flange @ np.diag([1.0, -1, -1]),
            atol=1e-12,
        )
    # Tip sphere: radius 1 mm, bottom at the site.
    tip_geom_z = model.geom_pos[ids.pen_tip_geom][2] + model.geom_size[ids.pen_tip_geom][0]
    assert tip_geom_z == pytest.approx(scene.PEN_LENGTH)


def test_pen_pose_at_home_is_pen_down(model):
    data = mujoco.MjData(model)
    scene.reset_home(model, data)
    pose_7 = scene.pen_pose(model, data)
    assert pose_7.shape == (7,)
    # Home: flange (0.39992, 0, 0.39981) with flange +z = world -z up to 0.025 deg and flange
    # x = world x, so the tip is 0.12 m below it and its frame is the world frame.
    np.testing.assert_allclose(pose_7[:3], [0.39992, 0, 0.39981 - 0.12], atol=1e-4)
    np.testing.assert_allclose(pose_7[3:], [1, 0, 0, 0], atol=1e-3)


def test_pen_pose_quaternion_is_unique_and_consistent(model, ids):
    for angle in np.linspace(-6.0, 6.0, 13):
        data = _forward(model, scene.HOME_QPOS + np.array([0, 0, 0, 0, 0, 0, angle]))
        pose_7 = scene.pen_pose(model, data)
        quat_4 = pose_7[3:]
        assert quat_4[0] >= 0 and np.linalg.norm(quat_4) == pytest.approx(1.0)
        R_world_tip = np.zeros(9)
        mujoco.mju_quat2Mat(R_world_tip, quat_4)
        np.testing.assert_allclose(R_world_tip, data.site_xmat[ids.tip_site], atol=1e-9)
        np.testing.assert_array_equal(pose_7[:3], data.site_xpos[ids.tip_site])


def test_tip_touching_paper_contacts_only_the_plane(model, ids):
    target = scene.PAPER_CENTER - np.array([0, 0, 0.0005])
    q_7 = _ik_tip_down(model, ids, target, scene.HOME_QPOS)
    data = _forward(model, q_7)
    np.testing.assert_allclose(data.site_xpos[ids.tip_site], target, atol=1e-9)
    assert data.ncon == 1
    contact = data.contact[0]
    assert {int(contact.geom1), int(contact.geom2)} == {ids.pen_tip_geom, ids.paper_contact_geom}
    assert contact.dist == pytest.approx(-0.0005, abs=1e-9)
    assert contact.dim == 1
    data = _forward(model, _ik_tip_down(model, ids, target + [0, 0, 0.005], q_7))
    assert data.ncon == 0


def _settle(model, q_start_7, q_target_7, seconds=0.8) -> mujoco.MjData:
    data = _forward(model, q_start_7)
    data.ctrl[:] = q_target_7
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)  # positions and contact forces of the final state
    return data


@pytest.mark.parametrize("press_mm", [1.0, 2.0, 3.0])
def test_holder_compression_balances_the_contact_force(model, ids, press_mm):
    # The pen holder's tip commanded press_mm below the paper: at rest the pen has slid back by
    # about that (the firm paper gives under 0.05 mm), and the spring's force k x c equals the
    # paper's normal force on the tip (the pen is weightless under gravcomp).
    q_above = _ik_tip_down(model, ids, scene.PAPER_CENTER + [0, 0, 0.005], scene.HOME_QPOS)
    q_press = _ik_tip_down(model, ids, scene.PAPER_CENTER - [0, 0, press_mm / 1e3], q_above)
    data = _settle(model, q_above, q_press)
    c = scene.compression(model, data)
    tip_z = data.site_xpos[ids.tip_site][2]
    # Where the holder's tip actually is (the arm gives a little) decides the compression.
    expected = scene.PAPER_CENTER[2] - tip_z
    assert c == pytest.approx(expected, abs=5e-5)
    assert abs(c - press_mm / 1e3) < 0.3e-3
    assert data.ncon == 1
    force_6 = np.zeros(6)
    mujoco.mj_contactForce(model, data, 0, force_6)
    assert force_6[0] == pytest.approx(scene.PEN_STIFFNESS * c, rel=2e-3)
    # The tip (pen_nib) is on the paper, the compression above the holder's tip.
    nib_z = data.site_xpos[ids.nib_site][2]
    assert abs(nib_z - scene.PAPER_CENTER[2]) < 5e-5
    axis_z = data.site_xmat[ids.tip_site][8]  # the pen's axis, up the pen, in world z
    assert nib_z - tip_z == pytest.approx(c * axis_z, abs=1e-9)


def test_pen_in_the_air_is_relaxed(model, ids):
    q_above = _ik_tip_down(model, ids, scene.PAPER_CENTER + [0, 0, 0.005], scene.HOME_QPOS)
    data = _settle(model, scene.HOME_QPOS, q_above)
    assert data.ncon == 0 and abs(scene.compression(model, data)) < 1e-6


def test_home_holds_still(model, ids):
    data = mujoco.MjData(model)
    scene.reset_home(model, data)
    tip_0 = data.site_xpos[ids.tip_site].copy()
    for _ in range(500):  # 1 s
        mujoco.mj_step(model, data)
    assert np.linalg.norm(data.site_xpos[ids.tip_site] - tip_0) < 5e-4
    # Without gravity compensation the same servos sag by more than that: gravcomp matters.
    no_comp = copy.copy(model)
    no_comp.body_gravcomp[:] = 0
    data = mujoco.MjData(no_comp)
    scene.reset_home(no_comp, data)
    for _ in range(500):
        mujoco.mj_step(no_comp, data)
    assert np.linalg.norm(data.site_xpos[ids.tip_site] - tip_0) > 5e-4


def test_camera_sees_paper_upright(model, ids):
    data = _forward(model, scene.HOME_QPOS)
    half = scene.PAPER_HALF
    corners_4x3 = scene.PAPER_CENTER + np.array(
        [[half, half, 0], [half, -half, 0], [-half, half, 0], [-half, -half, 0]]
    )
    pixels_4x2 = _camera_pixels(model, data, ids.camera, corners_4x3)
    assert np.all((pixels_4x2 > 2) & (pixels_4x2 < _IMAGE_SIZE - 2)), pixels_4x2
    assert model.cam_fovy[ids.camera] == 45
    # Image up = world +x and image right = world -y at the sheet centre (character upright).
    centre, ahead, right = _camera_pixels(
        model,
        data,
        ids.camera,
        scene.PAPER_CENTER + np.array([[0, 0, 0], [0.01, 0, 0], [0, -0.01, 0]]),
    )
    up_dir = (ahead - centre) / np.linalg.norm(ahead - centre)
    assert np.degrees(np.arccos(np.clip(up_dir @ [0, -1], -1, 1))) < 1.0
    right_dir = (right - centre) / np.linalg.norm(right - centre)
    assert right_dir[0] > 0.7
    # Far edge (x max) above the near edge, left edge (y max) left of the right edge.
    assert pixels_4x2[:2, 1].max() < pixels_4x2[2:, 1].min()
    assert pixels_4x2[[0, 2], 0].max() < pixels_4x2[[1, 3], 0].min()


def test_pen_in_camera_view_when_writing(model, ids):
    half_box = 0.05
    for dx, dy in [(half_box, half_box), (-half_box, -half_box), (0, 0)]:
        target = scene.PAPER_CENTER + np.array([dx, dy, 0])
        data = _forward(model, _ik_tip_down(model, ids, target, scene.HOME_QPOS))
        pen_points_2x3 = np.stack([target, target + [0, 0, 0.03]])
        pixels_2x2 = _camera_pixels(model, data, ids.camera, pen_points_2x3)
        assert np.all((pixels_2x2 > 0) & (pixels_2x2 < _IMAGE_SIZE))


def test_scene_elements(model, ids):
    np.testing.assert_allclose(model.body_pos[ids.paper_body], scene.PAPER_CENTER)
    np.testing.assert_allclose(model.geom_size[ids.paper_geom], [0.075, 0.075, 0.0005])
    np.testing.assert_allclose(model.geom_pos[ids.paper_geom], [0, 0, -0.0005])
    assert model.geom_matid[ids.paper_geom] >= 0
    np.testing.assert_allclose(model.geom_pos[ids.paper_contact_geom], 0)
    assert model.light_type[ids.light] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light_dir = model.light_dir[ids.light]
    np.testing.assert_allclose(
        light_dir, np.array([0.3, 0.2, -1]) / np.linalg.norm([0.3, 0.2, -1]), atol=1e-3
    )
    np.testing.assert_allclose(model.light_diffuse[ids.light], 0.8)
    np.testing.assert_allclose(model.vis.headlight.ambient, 0.3)


def test_load_model_returns_independent_copies():
    model_a = scene.load_model()
    model_a.body_mass[1] = 99.0
    assert scene.load_model().body_mass[1] == pytest.approx(0.88556)


def test_load_model_errors(tmp_path):
    with pytest.raises(CalligraxError, match="not found"):
        scene.load_model(tmp_path / "missing.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><geom type='nonsense'/></worldbody></mujoco>")
    with pytest.raises(CalligraxError, match="does not compile"):
        scene.load_model(bad)
    empty = mujoco.MjModel.from_xml_string("<mujoco/>")
    with pytest.raises(CalligraxError, match="joint1"):
        scene.scene_ids(empty)


def test_mjx_put_model(model):
    mjx_model = mjx.put_model(model)
    assert mjx_model.nq == 8


@pytest.mark.slow
def test_mjx_press_matches_c_mujoco(model, ids):
    q_above = _ik_tip_down(model, ids, scene.PAPER_CENTER + [0, 0, 0.002], scene.HOME_QPOS)
    q_press = _ik_tip_down(model, ids, scene.PAPER_CENTER - [0, 0, 0.002], q_above)
    data = _forward(model, q_above)
    data.ctrl[:] = q_press
    mjx_model, mjx_data = mjx.put_model(model), mjx.put_data(model, data)

    @jax.jit
    def rollout(mjx_data):
        def step(carry, _):
            carry = mjx.step(mjx_model, carry)
            return carry, (carry.site_xpos[ids.tip_site, 2], carry.qpos[ids.slide_qpos_adr])

        return jax.lax.scan(step, mjx_data, None, length=300)

    _, (tip_z_mjx, comp_mjx) = rollout(mjx_data)
    tip_z_c, comp_c = [], []
    for _ in range(300):
        mujoco.mj_step(model, data)
        tip_z_c.append(data.site_xpos[ids.tip_site, 2])
        comp_c.append(scene.compression(model, data))
    np.testing.assert_allclose(np.asarray(tip_z_mjx), tip_z_c, atol=2e-6)
    np.testing.assert_allclose(np.asarray(comp_mjx), comp_c, atol=2e-6)
    assert comp_c[-1] > 1.5e-3  # pressed 2 mm: the pen slid back into its holder
