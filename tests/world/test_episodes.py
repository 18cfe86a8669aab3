"""Closed-loop episodes: one episode's scores, rollouts of many episodes of any lengths, and
the eval config and its JSON-ready numbers."""

from __future__ import annotations

import dataclasses
import json
import types

import jax
import numpy as np
import pytest
from helpers import reference_plan

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.errors import ConfigError
from calligrax.eval import agents
from calligrax.eval import episodes as eval_episodes
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.world import engine as world_engine
from calligrax.world import episodes, render, scene

BOX = glyphs.WritingBox()

# --------------------------------------------------------------------------------------------
# Host-side pieces of the evaluation (no engine).


def test_score_episode_against_the_expert_itself():
    glyph = glyphs.load_glyph("一")
    plan = reference_plan()
    cfg = EvalConfig(seeds=1)
    # The reference rendering at the expert's ink width is a perfect canvas.
    width = cfg.score.reference_width_mm / 100.0 * glyphs.KANJIVG_SIZE
    perfect = glyphs.render_reference(glyph, 200, width)
    paper_z = float(scene.PAPER_CENTER[2])
    tip = plan.pose_Tx7[:, :3].copy()
    s = episodes.score_episode(tip, perfect, glyph, plan, paper_z)
    assert s["completion"] and s["finite"] and not s["departed"]
    assert s["dtw_mm"] == pytest.approx(0.0, abs=1e-9)
    assert s["first_departure_step"] == -1
    assert s["pen_down_steps"] == plan.pen_down_T.sum()

    # 6 mm sideways from step 100 on: departs exactly there (tolerance 5 mm).
    t0 = int(np.argmax(plan.pen_down_T))
    moved = tip.copy()
    moved[100:, 1] += 0.006
    assert t0 < 100
    s = episodes.score_episode(moved, perfect, glyph, plan, paper_z)
    assert s["first_departure_step"] == 100 and s["departed"] and s["dtw_mm"] > 0

    # Starting 3 cm away (a perturbed initial pose) is not a departure: the approach is left out.
    start = tip.copy()
    start[:t0, 0] += 0.03
    assert (
        episodes.score_episode(start, perfect, glyph, plan, paper_z)["first_departure_step"] == -1
    )

    # A diverged path: scored up to the first non-finite step, departed there.
    broken = tip.copy()
    broken[120:] = np.nan
    s = episodes.score_episode(broken, perfect, glyph, plan, paper_z)
    assert not s["finite"] and s["first_departure_step"] == 120

    # Never touching the paper: no DTW (NaN, written as null).
    lifted = tip + [0, 0, 0.01]
    blank = np.full((200, 200), 255, np.uint8)
    s = episodes.score_episode(lifted, blank, glyph, plan, paper_z)
    assert np.isnan(s["dtw_mm"]) and not s["completion"] and s["pen_down_steps"] == 0


def test_many_episodes_score_as_each_alone():
    """`score_episodes` (the glyph's reference built once, threads) equals a loop of
    `score_episode`."""
    glyph = glyphs.load_glyph("人")
    plan = episodes.reference_plan(scene.load_model(), glyph, BOX)
    width = EvalConfig().score.reference_width_mm / 100.0 * glyphs.KANJIVG_SIZE
    perfect = glyphs.render_reference(glyph, 200, width)
    rng = np.random.default_rng(0)
    boxes_BxNxN = np.stack([perfect, np.roll(perfect, 9, axis=1), perfect[::-1], 255 + 0 * perfect])
    tip_BxTx3 = plan.pose_Tx7[None, :, :3] + rng.normal(0, 0.002, (4, plan.num_steps, 3))
    paper_z_B = float(scene.PAPER_CENTER[2]) + np.array([0.0, 0.001, -0.001, 0.0])
    alone = [
        episodes.score_episode(tip_BxTx3[b], boxes_BxNxN[b], glyph, plan, paper_z_B[b])
        for b in range(4)
    ]
    together = episodes.score_episodes(tip_BxTx3, boxes_BxNxN, glyph, plan, paper_z_B)
    assert together == alone
    assert [s["completion"] for s in together] == [True, False, False, False]


def test_groups_sort_by_length_and_pad_to_one_shape():
    def groups(*args, **kw):
        return [g.tolist() for g in episodes.length_groups(*args, **kw)]

    assert groups([5] * 5, None) == [[0, 1, 2, 3, 4]]
    assert groups([5] * 5, 2) == [[0, 1], [2, 3], [4, 4]]
    assert groups([5] * 4, 9) == [[0, 1, 2, 3]]
    # Longest first; mixed lengths share a rollout unless told not to (the CPU).
    assert groups([3, 9, 3, 9, 5], 2) == [[1, 3], [4, 0], [2, 2]]
    assert groups([3, 9, 3, 9, 5], None, mix_lengths=False) == [[1, 3], [4, 4], [0, 2]]
    assert groups([3, 9, 3, 9, 5], 1, mix_lengths=False) == [[1], [3], [4], [0], [2]]


# --------------------------------------------------------------------------------------------
# Many episodes in one rollout.


@pytest.fixture(scope="module")
def small_engine():
    cfg = world_engine.RolloutConfig(
        record_images=False, chunk=4, render=render.RenderConfig(height=8, width=8, shadows=False)
    )
    return world_engine.Engine(scene.load_model(), cfg)


def test_one_rollout_of_several_characters_and_lengths_is_each_alone(small_engine):
    """Episodes of two characters and three lengths in one rollout: each episode's path and
    canvas are what it gives alone, the rows after its end hold its last one, and its canvas
    stops inking at its end."""
    engine = small_engine
    chars = ["一", "人", "人"]
    steps_B = [11, 7, 9]
    agent = agents.expert_agent(engine.model, glyphs.WritingBox(), "一人")
    pert = engine.perturbations(np.arange(3), 0.0, 1.0)
    together = episodes.rollout(engine, agent.planner, agent.initial_state(chars), pert, steps_B)
    assert len(together.timing) == (3 if episodes.on_cpu() else 1)
    out = together.rollout
    assert out.pose_BxTx7.shape == (3, 11, 7) and out.canvas_BxHxW.shape[0] == 3
    for b, (char, T) in enumerate(zip(chars, steps_B, strict=True)):
        one = jax.tree.map(lambda x, b=b: x[b : b + 1], pert)
        alone = engine.rollout(agent.planner, agent.initial_state([char]), one, T)
        np.testing.assert_allclose(out.pose_BxTx7[b, :T], alone.pose_BxTx7[0], atol=1e-6)
        np.testing.assert_allclose(out.canvas_BxHxW[b], alone.canvas_BxHxW[0], atol=1e-6)
        assert (out.pose_BxTx7[b, T:] == out.pose_BxTx7[b, T - 1]).all()
    # 一 presses from step 94 on: of two copies, the one stopped at step 105 has inked what a
    # rollout of 105 steps inks (the same batch: bit for bit), less than the one that goes on.
    args = (agent.planner, agent.initial_state(["一"] * 2),
            jax.tree.map(lambda x: x[np.array([0, 0])], pert))  # fmt: skip
    two = engine.rollout(*args, 125, steps_B=np.array([125, 105]))
    short = engine.rollout(*args, 105)
    np.testing.assert_array_equal(two.canvas_BxHxW[1], short.canvas_BxHxW[1])
    np.testing.assert_array_equal(two.pose_BxTx7[1, :105], short.pose_BxTx7[1])
    assert 0 < two.canvas_BxHxW[1].sum() < two.canvas_BxHxW[0].sum()


def test_rollouts_at_once_give_what_one_at_a_time_gives(small_engine, monkeypatch):
    """Three rollouts (three lengths) in two threads: every episode's rows and canvas bit for
    bit as one rollout at a time gives them, the timing entries in the groups' order, and the
    progress counted over every rollout's steps."""
    engine = small_engine
    chars = ["一", "人", "人", "一"]
    steps_B = [9, 7, 5, 9]
    agent = agents.expert_agent(engine.model, glyphs.WritingBox(), "一人")
    pert = engine.perturbations(np.arange(4), 1.0, 1.0)
    runs, chunks = {}, []
    real = engine.rollout

    def counted(*args, on_chunk=None, **kw):
        def count(steps):
            chunks.append(steps)
            on_chunk(steps)

        return real(*args, on_chunk=count, **kw)

    monkeypatch.setattr(engine, "rollout", counted)
    for workers in (1, 2):
        monkeypatch.setattr(episodes, "concurrent_rollouts", lambda engine, w=workers: w)
        runs[workers] = episodes.rollout(
            engine, agent.planner, agent.initial_state(chars), pert, steps_B, batch=2
        )
    one, two = runs[1], runs[2]
    assert [t["steps"] for t in two.timing] == [t["steps"] for t in one.timing]
    for field in ("pose_BxTx7", "qpos_BxTx7", "target_BxTx7", "compression_BxT", "canvas_BxHxW"):
        np.testing.assert_array_equal(getattr(two.rollout, field), getattr(one.rollout, field))
    groups = episodes.rollout_groups(steps_B, 2)
    assert sum(chunks) == 2 * sum(int(np.asarray(steps_B)[g].max()) - 1 for g in groups)


def test_only_a_cpu_with_graph_ik_runs_rollouts_at_once(small_engine, monkeypatch):
    monkeypatch.setattr(episodes, "on_cpu", lambda: True)
    monkeypatch.setattr(episodes._platform, "cpu_cores", lambda: 4)
    assert episodes.concurrent_rollouts(small_engine) == 2
    monkeypatch.setattr(episodes._platform, "cpu_cores", lambda: 1)
    assert episodes.concurrent_rollouts(small_engine) == 1
    monkeypatch.setattr(episodes._platform, "cpu_cores", lambda: 2)
    mink = types.SimpleNamespace(cfg=dataclasses.replace(small_engine.cfg, ik_backend="mink"))
    assert episodes.concurrent_rollouts(mink) == 1
    monkeypatch.setattr(episodes, "on_cpu", lambda: False)
    assert episodes.concurrent_rollouts(small_engine) == 1


def test_eval_config_is_validated():
    for bad in (
        dict(seeds=0),
        dict(first_seed=-1),
        dict(batch=0),
        dict(lighting_scale=-1.0),
        dict(max_steps=1),
        dict(video_size=33),
    ):
        with pytest.raises(ConfigError):
            EvalConfig(**bad)


def test_nan_becomes_null():
    out = eval_episodes.nan_to_none(
        {"a": float("nan"), "b": (1, np.float32(2.5)), "c": np.bool_(True)}
    )
    assert json.dumps(out) == '{"a": null, "b": [1, 2.5], "c": true}'
