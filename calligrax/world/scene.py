"""The MuJoCo scene: the xArm7 with its pen, the table, the paper and the overview camera.

The model is `scene.xml` of the package's `assets/xarm7/` (our own MJCF, see its README.md;
the repository's top-level `assets/xarm7` links there).
World frame: table top at z = 0, `link_base` at the origin, +x forward from the robot, +z up.
The paper body `paper` sits at `PAPER_CENTER`, the centre of the sheet's top surface.

The pen pose used everywhere is the 7-vector (tip xyz [m], tip site quaternion wxyz, w >= 0).
The `pen_tip` site's z axis points from the tip back up the pen, so a pen pointing straight
down with flange x = world +x has the identity quaternion (1, 0, 0, 0).

The pen rides in a sprung holder: the `pen_tip` site is fixed to the holder (where the tip is
with the spring relaxed), and the pen slides back along its axis on the joint `pen_slide`
against a spring when it meets the paper. Its position is the `compression` [m, >= 0], what
the holder's encoder reads; the tip itself (site `pen_nib`, where the ink is) sits that far up
the pen from `pen_tip`. IK plans for the seven arm joints with the slide relaxed: `pen_tip`
is on the holder, so its kinematics do not depend on the slide.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from calligrax import resources
from calligrax.errors import CalligraxError

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7")
ARM_ACTUATORS = ("act1", "act2", "act3", "act4", "act5", "act6", "act7")
HOME_KEY = "home"
HOME_QPOS = np.array([0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0])
HOME_QPOS.setflags(write=False)

PAPER_HALF = 0.075
PAPER_CENTER = np.array([0.42, 0.0, 0.0005])
PAPER_CENTER.setflags(write=False)
PEN_LENGTH = 0.12

PEN_TIP_SITE = "pen_tip"
PEN_NIB_SITE = "pen_nib"
PEN_SLIDE_JOINT = "pen_slide"
PEN_STIFFNESS = 250.0  # N/m, the pen_slide spring (assets/xarm7/xarm7.xml)
FLANGE_SITE = "flange"
PAPER_BODY = "paper"
PAPER_GEOM = "paper"
PAPER_CONTACT_GEOM = "paper_contact"
PEN_TIP_GEOM = "pen_tip"
CAMERA = "overview"
LIGHT = "sun"


@functools.lru_cache(maxsize=4)
def _compile(path: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(path)


def load_model(path: Path | str | None = None) -> mujoco.MjModel:
    """Compiles the scene (once per path) and returns a private copy of it.

    Args:
      path: the scene XML; default the packaged one (`resources.scene_xml()`).

    Returns:
      A fresh `mujoco.MjModel` the caller may modify without affecting later calls.

    Raises:
      CalligraxError: the XML file is missing or does not compile.
    """
    xml = resources.scene_xml() if path is None else Path(path)
    if not xml.is_file():
        hint = "the package is missing its assets: reinstall it" if path is None else "no file"
        raise CalligraxError(f"scene XML not found: {xml} ({hint})")
    try:
        model = _compile(str(xml.resolve()))
    except ValueError as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else "unknown error"
        raise CalligraxError(f"scene XML {xml} does not compile: {first_line}") from err
    return copy.copy(model)


@dataclass(frozen=True)
class SceneIds:
    """MuJoCo ids of the scene elements calligrax uses.

    Attributes:
      tip_site: site `pen_tip` (on the holder: the tip with the spring relaxed).
      nib_site: site `pen_nib` (on the sliding pen: the tip itself).
      flange_site: site `flange` (the link7 origin).
      paper_body: body `paper`.
      paper_geom: the visual sheet box `paper`.
      paper_contact_geom: the invisible contact plane `paper_contact`.
      pen_tip_geom: the tip sphere `pen_tip`, the only arm geom that collides.
      camera: camera `overview`.
      light: light `sun`.
      qpos_adr: qpos addresses of joint1..joint7 (7 ints).
      dof_adr: dof (qvel) addresses of joint1..joint7 (7 ints).
      slide_qpos_adr: qpos address of `pen_slide` (the compression).
    """

    tip_site: int
    nib_site: int
    flange_site: int
    paper_body: int
    paper_geom: int
    paper_contact_geom: int
    pen_tip_geom: int
    camera: int
    light: int
    qpos_adr: tuple[int, ...]
    dof_adr: tuple[int, ...]
    slide_qpos_adr: int


def _require(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, kind: str) -> int:
    obj_id = mujoco.mj_name2id(model, obj, name)
    if obj_id < 0:
        raise CalligraxError(
            f"model has no {kind} named {name!r}; load the scene with calligrax.world.scene.load_model()"
        )
    return obj_id


def scene_ids(model: mujoco.MjModel) -> SceneIds:
    """Looks up the ids of the scene elements.

    Raises:
      CalligraxError: an element is missing (the model is not our scene).
    """
    obj = mujoco.mjtObj
    joints = [_require(model, obj.mjOBJ_JOINT, name, "joint") for name in ARM_JOINTS]
    return SceneIds(
        tip_site=_require(model, obj.mjOBJ_SITE, PEN_TIP_SITE, "site"),
        nib_site=_require(model, obj.mjOBJ_SITE, PEN_NIB_SITE, "site"),
        flange_site=_require(model, obj.mjOBJ_SITE, FLANGE_SITE, "site"),
        paper_body=_require(model, obj.mjOBJ_BODY, PAPER_BODY, "body"),
        paper_geom=_require(model, obj.mjOBJ_GEOM, PAPER_GEOM, "geom"),
        paper_contact_geom=_require(model, obj.mjOBJ_GEOM, PAPER_CONTACT_GEOM, "geom"),
        pen_tip_geom=_require(model, obj.mjOBJ_GEOM, PEN_TIP_GEOM, "geom"),
        camera=_require(model, obj.mjOBJ_CAMERA, CAMERA, "camera"),
        light=_require(model, obj.mjOBJ_LIGHT, LIGHT, "light"),
        qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        slide_qpos_adr=int(
            model.jnt_qposadr[_require(model, obj.mjOBJ_JOINT, PEN_SLIDE_JOINT, "joint")]
        ),
    )


def compression(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """The pen's compression in its holder, m (the `pen_slide` position; 0 = relaxed)."""
    return float(data.qpos[scene_ids(model).slide_qpos_adr])


def pen_pose(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The pen pose from the current kinematics (call after `mj_forward`/`mj_kinematics`).

    Returns:
      pose_7: float64 (7,): `pen_tip` site position xyz [m] in the world frame, then the
        site's orientation as a unit quaternion wxyz with w >= 0.
    """
    site = _require(model, mujoco.mjtObj.mjOBJ_SITE, PEN_TIP_SITE, "site")
    quat_4 = np.empty(4)
    mujoco.mju_mat2Quat(quat_4, data.site_xmat[site])
    # q and -q are the same rotation; w >= 0 makes the pose unique for learning and metrics.
    if quat_4[0] < 0.0:
        quat_4 = -quat_4
    return np.concatenate([data.site_xpos[site], quat_4])


def reset_home(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Resets `data` to keyframe `home` (qpos and ctrl, zero velocity, t = 0) and runs mj_forward."""
    key = _require(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY, "keyframe")
    mujoco.mj_resetDataKeyframe(model, data, key)
    mujoco.mj_forward(model, data)
