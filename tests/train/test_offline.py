"""Offline errors: the sign-invariant angle and the evaluator against the loss's definitions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from tiny_train import tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import geometry
from calligrax.policy import loss, model
from calligrax.train import dataset as train_dataset
from calligrax.train import offline

# ----------------------------------------------------------------------------------- offline


def test_rotation_angle_is_sign_invariant():
    angles = np.radians([0.0, 0.5, 10.0, 90.0, 179.0])
    q = np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], axis=1)
    ident = np.tile([1.0, 0, 0, 0], (len(angles), 1))
    got = jax.jit(geometry.rotation_angle_deg)(
        jnp.asarray(q, jnp.float32), jnp.asarray(ident, jnp.float32)
    )
    np.testing.assert_allclose(got, np.degrees(angles), atol=2e-3)
    flipped = geometry.rotation_angle_deg(
        jnp.asarray(-q, jnp.float32), jnp.asarray(ident, jnp.float32)
    )
    np.testing.assert_allclose(flipped, got, atol=1e-5)


def test_evaluator_agrees_with_the_loss_definitions(demos_dir, dataset, straight):
    cfg = tiny_config(demos_dir)
    evaluator = offline.Evaluator(cfg, dataset, chunk=4)
    t = dataset.val_idx_V[:7]  # not a multiple of the chunk (4): padding must not leak in
    e = evaluator.per_window(straight.state.params, t)

    @jax.jit
    def reference(params, t):
        batch = train_dataset.gather_batch(dataset.device, t, cfg.model.window)
        return batch, model.policy_apply(params, cfg.model, batch, None, train=False)

    batch, out = reference(straight.state.params, jnp.asarray(t))
    terms = loss.pose_errors(out["next_pose_Bx7"], batch.next_pose_Bx7)
    for k, v in terms.items():
        np.testing.assert_allclose(e[k].mean(), v, rtol=1e-5)
    np.testing.assert_allclose(
        e["mse_image"].mean(),
        jnp.mean((out["next_image_BxHxWx3"] - batch.next_image_BxHxWx3) ** 2),
        rtol=1e-5,
    )
    # Translation error in mm, by hand: de-normalize with the std and compare.
    d = (out["next_pose_Bx7"][:, :3] - batch.next_pose_Bx7[:, :3]) * dataset.norm.pose_std_3
    np.testing.assert_allclose(e["trans_err_mm"], 1e3 * np.linalg.norm(d, axis=1), rtol=1e-4)


def test_report_says_which_updates_its_speed_covers(tmp_path):
    report = {"run_dir": "runs/r", "step": 9800, "device": "cpu", "steps_per_s": 10.0,
              "samples_per_s": 160.0, "wall_s": 150.0, "offline": {}}  # fmt: skip
    whole = offline.report_markdown(report, tiny_config(tmp_path))
    assert "10.00 steps/s (160 samples/s), 2.5 min in all." in whole
    last = offline.report_markdown({**report, "first_step": 8400}, tiny_config(tmp_path))
    assert "in all" not in last
    assert "last segment (steps 8400 to 9800: a DAgger round or a resume)" in last
