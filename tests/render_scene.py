"""A test scene for the ray-cast camera (tests/world/test_render.py, test_static_image.py):
a paper sheet on a table, one primitive of each kind, a hinged stick, two cameras."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.world import render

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


def load_scene():
    """(model, data, mjx_model, mjx_data, ids) of `XML`, its poses current."""
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mjx_model = mjx.put_model(model)
    mjx_data = jit_kinematics(mjx_model, mjx.put_data(model, data))
    ids = Ids(model.body("paper").id, model.geom("paper").id, model.camera("top").id)
    return model, data, mjx_model, mjx_data, ids


jit_render = jax.jit(render.render, static_argnames=("cam_id", "ids", "cfg"))
jit_kinematics = jax.jit(render.kinematics)


def pen_to(model, data, ids, target_3):
    """Moves data.qpos so the pen tip is at target_3 (damped least squares, C MuJoCo)."""
    jac = np.zeros((3, model.nv))
    for _ in range(100):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = target_3 - data.site_xpos[ids.tip_site]
        mujoco.mj_jacSite(model, data, jac, None, ids.tip_site)
        data.qpos[:] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), err)
    assert np.linalg.norm(err) < 1e-3
