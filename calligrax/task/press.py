"""Pressing by feel: the commanded pen height from the compression the sprung holder measures.

The pen rides in a sprung holder (`calligrax.world.scene`): when its tip meets the paper, the
pen slides back into the holder by the compression c. While it touches, the tip is on the
paper, so the paper's height is felt, not assumed:

    surface = tip_z + c * a_z,

with tip_z the measured height of the `pen_tip` site (the tip with the spring relaxed) and a_z
the z component of the pen's axis (up the pen; 1 for a vertical pen). To press with the
target compression c* the holder's tip goes to `surface - c* a_z`. Until the pen touches, a
press that was asked for goes down `search_step` a control step below the measured tip,
whatever the planned height, so it finds the paper wherever it is and meets it at most one
search step deep. A higher sheet is met earlier and never pressed deeper than c*.

One pure function, vmapped by the engine, used by the expert's replay (`world.engine`), the
C MuJoCo writing cell (`world.cell`) and the policy's planner rules (`policy.rules`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from calligrax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class PressConfig:
    """How a press is regulated (m).

    The compression a press holds is an argument of `press_height` (the expert's style's,
    or the demonstrations' mean for the policy).

    Attributes:
      touch: a compression above this means the pen touches the paper.
      search_step: a press that does not touch yet goes this far a control step
        below the measured tip.
    """

    touch: float = 0.0001
    search_step: float = 0.0015

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and 0 < value < 0.006):
                raise ConfigError(
                    f"PressConfig.{f.name}={value!r}: must be in (0, 0.006) m "
                    "(the holder's travel is 6 mm)"
                )


def axis_z(quat_4):
    """z component of the pen axis (the site's z axis) for a unit quaternion wxyz, (...,)."""
    return 1.0 - 2.0 * (quat_4[..., 1] ** 2 + quat_4[..., 2] ** 2)


def felt_surface(tip_7, compression):
    """The paper height under a touching pen, world m: tip_z + c * a_z."""
    return tip_7[..., 2] + compression * axis_z(tip_7[..., 3:])


def press_height(z_plan, press, tip_7, compression, target_compression, cfg: PressConfig):
    """The commanded height of the `pen_tip` site for one control step, world m.

    Args:
      z_plan: the planned height (the expert's plan, or the policy's prediction), m.
      press: bool, the plan asks for the pen on the paper.
      tip_7: the measured pen pose (`pen_tip`: xyz m, quaternion wxyz).
      compression: the measured compression, m.
      target_compression: the compression to hold while pressing, m.
      cfg: `touch` and `search_step`.

    Returns:
      Where pressing: surface - c* a_z when touching, else `search_step` below the measured
      tip (the planned height is not used). Where lifted: the planned height, but never deeper
      than the target press on a touching pen (a high sheet met on the way down).
    """
    touching = compression > cfg.touch
    a_z = axis_z(tip_7[..., 3:])
    z_press = felt_surface(tip_7, compression) - target_compression * a_z
    z_down = jnp.where(touching, z_press, tip_7[..., 2] - cfg.search_step)
    z_up = jnp.where(touching, jnp.maximum(z_plan, z_press), z_plan)
    return jnp.where(press, z_down, z_up)
