"""DART's noisy executor (`task.dart`) in the kinematic world of tests/task/test_feedback.py:
stalls, drift, and without noise the expert's own execution."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from kinematic_pen import kinematic_rollout, return_xy, straight_plan

from calligrax.errors import ConfigError
from calligrax.task import dart, feedback


def _state(ref, noise=dart.NoiseConfig(), seed=0):
    refs = jax.tree.map(lambda x: jnp.asarray(x)[None], ref)
    state = dart.initial_state(
        refs, jax.random.key(seed)[None], ref.pose_Tx7[:1], noise, control_hz=20.0
    )
    return jax.tree.map(lambda x: x[0], state)


def _rollout(ref, state, extra=0):
    """`kinematic_rollout` of DART's execution from the plan's first reference tip."""
    return kinematic_rollout(dart.planner, ref, ref.tip_Tx3[0], -1, jnp.zeros(2), state, extra)


def test_without_noise_it_executes_the_experts_label():
    ref = straight_plan()
    tips, labels, sent = _rollout(ref, _state(ref))
    np.testing.assert_array_equal(np.asarray(sent), np.asarray(labels.pose_7))
    # Step for step the expert's own execution (`feedback.planner`).
    refs = jax.tree.map(lambda x: jnp.asarray(x)[None], ref)
    own = jax.tree.map(lambda x: x[0], feedback.initial_state(refs, ref.pose_Tx7[:1]))
    expected = kinematic_rollout(feedback.planner, ref, ref.tip_Tx3[0], -1, jnp.zeros(2), own)
    jax.tree.map(np.testing.assert_array_equal, (tips, labels, sent), expected)


def test_the_phase_waits_for_a_stalled_pen_and_then_goes_on():
    ref = straight_plan()
    noise = dart.NoiseConfig(hold_rate=0.2, hold_steps=4)
    tips, labels, sent = _rollout(ref, _state(ref, noise))
    sent, phase = np.asarray(sent), np.asarray(labels.phase)
    held = np.all(sent[1:] == sent[:-1], axis=1) & (
        np.asarray(ref.pose_Tx7)[1:79, 0] != np.asarray(ref.pose_Tx7)[:78, 0]
    )
    assert held.sum() >= 4  # some stalls fell on the moving part
    assert phase[-1] < 78  # the stalls cost time: the phase is behind the clock
    assert np.all(np.diff(phase) >= 0)
    # A label never stalls: it is the plan's next step from the pen plus a bounded return.
    assert not np.any(
        np.all(np.asarray(labels.pose_7)[1:] == np.asarray(labels.pose_7)[:-1], axis=1) & held
    )


def test_dart_drift_has_the_asked_size_and_the_label_corrects_it():
    ref = straight_plan(400)
    noise = dart.NoiseConfig(drift_m=0.002, drift_time_s=0.5)
    tips, labels, sent = _rollout(ref, _state(ref, noise, seed=3))
    executed_minus_label = np.asarray(sent)[:, :2] - np.asarray(labels.pose_7)[:, :2]
    assert 0.0012 < executed_minus_label.std() < 0.0028
    # The pen is off the path by the drift, and the label brings it back: its return from the
    # pen points towards the reference tip.
    phase = np.asarray(labels.phase)
    off = np.asarray(ref.tip_Tx3)[phase, :2] - np.asarray(tips)[:, :2]
    back = return_xy(ref, tips, labels)
    big = np.linalg.norm(off, axis=1) > 0.001
    assert big.sum() > 50
    cos = np.sum(off[big] * back[big], axis=1) / np.linalg.norm(off[big], axis=1)
    np.testing.assert_allclose(cos, np.linalg.norm(back[big], axis=1), rtol=1e-3, atol=1e-6)


def test_bad_settings_are_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"--noise 20.0 mm: must be in \[0, 10\] mm"):
        dart.NoiseConfig(drift_m=0.02)
    with pytest.raises(ConfigError, match=r"--holds 1.5: must be in \[0, 1\) per step"):
        dart.NoiseConfig(hold_rate=1.5)
    assert dataclasses.asdict(dart.NoiseConfig())["drift_m"] == 0.0
