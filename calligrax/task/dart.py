"""DART's noisy executor: the feedback expert's label, executed with a drift and stalls.

Laskey et al.'s DART (docs/decisions.md#dart) injects noise into the supervisor's execution, so
that its demonstrations visit states off its own path, and records the supervisor's correction
there. Here the executed command is the feedback expert's label of the measured state
(`task.feedback.planner`) plus a smooth x-y drift (Ornstein-Uhlenbeck, `NoiseConfig.drift_m`)
and, now and then, a stall that holds the last executed command for `hold_steps` steps; the
label, not what was executed, is the trace the engine records. Pure JAX for one seed.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from calligrax.errors import ConfigError
from calligrax.task import feedback


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """DART's injected noise: what the executed command adds to the expert's label.

    Attributes:
      drift_m: std of a smooth x-y drift (Ornstein-Uhlenbeck) added to the command, m.
      drift_time_s: its correlation time, s.
      hold_rate: per control step, the chance that the executed command freezes (a stall).
      hold_steps: how many steps a stall lasts.
      start_scale: the execution starts from the arm's initial joints perturbed as in
        evaluation at this pose scale (`world.perturb`, factor `initial_joints`); the
        reference replay starts from home. Used only where there is drift or stalls.
    """

    drift_m: float = 0.0
    drift_time_s: float = 0.5
    hold_rate: float = 0.0
    hold_steps: int = 4
    start_scale: float = 1.0

    def __post_init__(self):
        if not (isinstance(self.drift_m, int | float) and 0 <= self.drift_m <= 0.01):
            raise ConfigError(f"--noise {self.drift_m * 1e3!r} mm: must be in [0, 10] mm")
        if not (isinstance(self.drift_time_s, int | float) and self.drift_time_s > 0):
            raise ConfigError(f"NoiseConfig.drift_time_s={self.drift_time_s!r}: must be > 0")
        if not (isinstance(self.hold_rate, int | float) and 0 <= self.hold_rate < 1):
            raise ConfigError(f"--holds {self.hold_rate!r}: must be in [0, 1) per step")
        if not (isinstance(self.hold_steps, int) and self.hold_steps >= 1):
            raise ConfigError(f"NoiseConfig.hold_steps={self.hold_steps!r}: must be an int >= 1")
        if not (isinstance(self.start_scale, int | float) and 0 <= self.start_scale <= 10):
            raise ConfigError(f"--start {self.start_scale!r}: must be in [0, 10] (1: evaluation's)")

    @property
    def any(self) -> bool:
        return self.drift_m > 0 or self.hold_rate > 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """`planner`'s state for one seed (`initial_state` batches it).

    Attributes:
      expert: the feedback expert's state (`feedback.PlannerState`: its phase and label).
      key: the seed's noise key (typed PRNG key; a fresh fold per step).
      drift_xy: the current drift, m.
      hold_left: steps the current stall still lasts.
      sent_7: the last executed command (what a stall holds).
      decay, drift_std, hold_rate, hold_steps: the `NoiseConfig` as numbers (0 std and rate:
        the expert's own execution, label = command).
    """

    expert: feedback.PlannerState
    key: jax.Array
    drift_xy: jax.Array
    hold_left: jax.Array
    sent_7: jax.Array
    decay: jax.Array
    drift_std: jax.Array
    hold_rate: jax.Array
    hold_steps: jax.Array

    @property
    def trace(self) -> feedback.Label:
        """The expert's label of the last step (what the engine records)."""
        return self.expert.trace


def initial_state(
    refs: feedback.Reference, keys, start_7, noise: NoiseConfig, control_hz: float
) -> PlannerState:
    """The batched `planner` state: references (leading axis B), one noise key per seed, the
    start poses (B, 7) (the plans' first rows), the noise of every seed."""
    B = refs.last.shape[0]
    f32 = jnp.float32
    full = lambda v, dtype=f32: jnp.full((B,), v, dtype)  # noqa: E731
    start_7 = jnp.asarray(start_7, f32)
    return PlannerState(
        expert=feedback.initial_state(refs, start_7),
        key=keys,
        drift_xy=jnp.zeros((B, 2), f32),
        hold_left=full(0, jnp.int32),
        sent_7=start_7,
        decay=full(math.exp(-1.0 / (noise.drift_time_s * control_hz))),
        drift_std=full(noise.drift_m),
        hold_rate=full(noise.hold_rate),
        hold_steps=full(noise.hold_steps, jnp.int32),
    )


def planner(state: PlannerState, obs, cfg: feedback.FeedbackConfig = feedback.FeedbackConfig()):
    """The engine planner (`world.engine`): the expert's label of the measured state
    (`feedback.planner`), executed with the state's noise (a drift in x-y and stalls); the
    label is the trace."""
    target, expert = feedback.planner(state.expert, obs, cfg=cfg)
    k_drift, k_hold = jax.random.split(jax.random.fold_in(state.key, obs.step))
    a = state.decay
    drift = a * state.drift_xy + jnp.sqrt(1 - a * a) * state.drift_std * jax.random.normal(
        k_drift, (2,)
    )
    start = (state.hold_left == 0) & (jax.random.uniform(k_hold) < state.hold_rate)
    hold_left = jnp.where(start, state.hold_steps - 1, jnp.maximum(state.hold_left - 1, 0))
    holding = start | (state.hold_left > 0)
    sent = jnp.where(holding, state.sent_7, target.at[:2].add(drift))
    new = dataclasses.replace(
        state, expert=expert, drift_xy=drift, hold_left=hold_left, sent_7=sent
    )
    return sent, new
