"""The batched MJX engine against the C MuJoCo cell, and what perturbation seeds change."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calligrax.task import expert, glyphs, metrics
from calligrax.world import cell, ink, render, scene
from calligrax.world import engine as world_engine


def _noiseless(pert):
    """`pert` without the arm's tracking noise, so that physics compares with C MuJoCo and
    across seeds exactly (the noise itself: tests/world/test_perturb.py)."""
    return dataclasses.replace(pert, tracking_noise_std=jnp.zeros_like(pert.tracking_noise_std))


@pytest.fixture(scope="module")
def setup():
    model = scene.load_model()
    plan = expert.plan(
        glyphs.load_glyph("一"), start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model)
    )
    reference = cell.execute(model, plan)
    engine = world_engine.Engine(
        model, world_engine.RolloutConfig(render=render.RenderConfig(24, 24, shadows=False))
    )
    parts = [
        engine.perturbations([0], 0.0, 0.0),  # 0: nominal
        engine.perturbations([3], 1.0, 0.0),  # 1: seed 3, lighting only
        engine.perturbations([3], 0.0, 1.0),  # 2: seed 3, pose only
        engine.perturbations([0], 0.0, 0.0),  # 3: nominal again
    ]
    pert = _noiseless(jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts))
    state = world_engine.expert_state([plan], 4)
    first = engine.rollout(world_engine.expert_planner, state, pert, plan.num_steps)
    again = engine.rollout(world_engine.expert_planner, state, pert, plan.num_steps)
    return plan, reference, first, again


def test_mjx_rollout_agrees_with_c_mujoco(setup):
    plan, reference, out, _ = setup
    tip_err = np.linalg.norm(out.pose_BxTx7[0, :, :3] - reference.pose_Tx7[:, :3], axis=1)
    assert tip_err.max() < 1e-3
    a, b = out.canvas_BxHxW[0] > 0.5, reference.canvas_HxW > 0.5
    assert b.sum() > 1000
    assert (a & b).sum() / (a | b).sum() >= 0.95


def test_shapes_and_targets(setup):
    plan, _, out, _ = setup
    B, T = 4, plan.num_steps
    assert out.pose_BxTx7.shape == (B, T, 7) and out.qpos_BxTx7.shape == (B, T, 7)
    assert out.image_BxTxHxWx3.shape == (B, T, 24, 24, 3)
    assert out.image_BxTxHxWx3.dtype == np.uint8
    # The plan's poses; only the heights of its presses are pressed by feel.
    np.testing.assert_allclose(out.target_BxTx7[0, 1:, :2], plan.pose_Tx7[1:, :2], atol=1e-6)
    np.testing.assert_allclose(out.target_BxTx7[0, 1:, 3:], plan.pose_Tx7[1:, 3:], atol=1e-6)
    up = ~plan.pen_down_T[1:] & (plan.pose_Tx7[1:, 2] > cell.paper_z(scene.load_model()) + 0.002)
    np.testing.assert_allclose(out.target_BxTx7[0, 1:, 2][up], plan.pose_Tx7[1:, 2][up], atol=1e-6)
    assert out.compression_BxT.shape == (B, T)
    assert np.median(out.compression_BxT[0][plan.pen_down_T]) == pytest.approx(0.0015, abs=3e-4)
    np.testing.assert_allclose(np.linalg.norm(out.pose_BxTx7[..., 3:], axis=-1), 1.0, atol=1e-4)


def test_lighting_changes_pixels_not_physics(setup):
    _, _, out, _ = setup
    np.testing.assert_array_equal(out.pose_BxTx7[1], out.pose_BxTx7[0])
    np.testing.assert_array_equal(out.canvas_BxHxW[1], out.canvas_BxHxW[0])
    diff = np.abs(out.image_BxTxHxWx3[1].astype(int) - out.image_BxTxHxWx3[0].astype(int))
    assert diff.mean() > 1.0


def test_pose_perturbation_changes_physics(setup):
    _, _, out, _ = setup
    assert np.abs(out.pose_BxTx7[2, :, :3] - out.pose_BxTx7[0, :, :3]).max() > 5e-4
    assert np.abs(out.qpos_BxTx7[2, 0] - out.qpos_BxTx7[0, 0]).max() > 1e-3  # initial joints


def test_a_seed_reproduces_itself_exactly(setup):
    _, _, out, again = setup
    for a, b in ((out, out), (out, again)):
        np.testing.assert_array_equal(a.pose_BxTx7[3], b.pose_BxTx7[0])
        np.testing.assert_array_equal(a.image_BxTxHxWx3[3], b.image_BxTxHxWx3[0])
        np.testing.assert_array_equal(a.canvas_BxHxW[3], b.canvas_BxHxW[0])
    np.testing.assert_array_equal(out.pose_BxTx7, again.pose_BxTx7)


def _mink_rollout(model, plan, perts):
    """The expert's rollout of `plan` with mink on the host (small camera, no images kept)."""
    cfg = world_engine.RolloutConfig(
        record_images=False, ik_backend="mink", render=render.RenderConfig(8, 8, shadows=False)
    )
    engine = world_engine.Engine(model, cfg)
    pert = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[engine.perturbations(*p) for p in perts])
    state = world_engine.expert_state([plan], len(perts))
    pert = _noiseless(pert)
    return engine.rollout(world_engine.expert_planner, state, pert, plan.num_steps)


def _assert_same_writing(glyph, graph, mink, rows):
    """The `rows` seeds of the graph-IK rollout write as the mink rollout's seeds do."""
    assert graph.ik_seconds == 0.0 and mink.ik_seconds > 0.0
    tips = graph.pose_BxTx7[rows, :, :3] - mink.pose_BxTx7[:, :, :3]
    assert 1e3 * np.linalg.norm(tips, axis=-1).max() < 0.05
    box = (0.42, 0.0), 0.1, (0.42, 0.0), ink.InkConfig()
    for a, b in zip(graph.canvas_BxHxW[rows], mink.canvas_BxHxW, strict=True):
        scores = [metrics.score_canvas(ink.box_image(c, *box), glyph, 0.1) for c in (a, b)]
        assert scores[0]["completion"] == scores[1]["completion"]
        assert abs(scores[0]["chamfer_mm"] - scores[1]["chamfer_mm"]) < 0.01


def test_in_graph_ik_writes_as_mink_does(setup):
    # The module's rollouts use the in-graph IK; mink reruns the nominal and pose-perturbed seeds.
    plan, _, graph, _ = setup
    mink = _mink_rollout(scene.load_model(), plan, [([0], 0.0, 0.0), ([3], 0.0, 1.0)])
    _assert_same_writing(glyphs.load_glyph("一"), graph, mink, [0, 2])


@pytest.mark.slow
def test_in_graph_ik_writes_sho_as_mink_does():
    model = scene.load_model()
    glyph = glyphs.load_glyph("書")
    plan = expert.plan(glyph, start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model))
    cfg = world_engine.RolloutConfig(
        record_images=False, render=render.RenderConfig(8, 8, shadows=False)
    )
    engine = world_engine.Engine(model, cfg)
    state = world_engine.expert_state([plan])
    graph = engine.rollout(
        world_engine.expert_planner, state, _noiseless(engine.perturbations([0], 0.0, 0.0)),
        plan.num_steps,
    )  # fmt: skip
    _assert_same_writing(glyph, graph, _mink_rollout(model, plan, [([0], 0.0, 0.0)]), [0])


def test_expert_state_pads_plans_to_a_given_length():
    short = expert.plan(glyphs.load_glyph("一"))
    long = expert.plan(glyphs.load_glyph("人"))
    state = world_engine.expert_state([short, long], length=400)
    assert state["plan_Tx7"].shape == (2, 400, 7) and state["down_T"].shape == (2, 400)
    # Each plan, then its last row held: the planner reads the same poses at every step.
    f32 = short.pose_Tx7.astype(np.float32)
    np.testing.assert_array_equal(state["plan_Tx7"][0, : short.num_steps], f32)
    np.testing.assert_array_equal(
        state["plan_Tx7"][0, short.num_steps :], f32[-1:].repeat(400 - short.num_steps, 0)
    )
    np.testing.assert_array_equal(state["down_T"][1, : long.num_steps], long.pen_down_T)
    assert not state["down_T"][1, long.num_steps :].any()
    # Without a length, the longest plan sets it; a shorter length never cuts a plan.
    assert world_engine.expert_state([short, long])["plan_Tx7"].shape[1] == long.num_steps
    assert world_engine.expert_state([long], length=10)["plan_Tx7"].shape[1] == long.num_steps
