"""DAgger (`train.dagger`): the labeled planner, disjoint seeds, and rounds that resume exactly."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_train import tiny_config

from calligrax.data import demo as data_demo
from calligrax.errors import ConfigError
from calligrax.eval.config import EvalConfig
from calligrax.policy import strokes
from calligrax.task import expert, feedback, glyphs
from calligrax.train import checkpoint, dagger, rounds
from calligrax.train.config import DaggerConfig, apply_overrides
from calligrax.world import cell, perturb, render, scene
from calligrax.world import engine as world_engine


def test_training_rollouts_never_use_an_evaluation_seed():
    seeds = {dagger.dagger_seed(r, c, j) for r in range(1, 4) for c in range(5) for j in (0, 999)}
    assert len(seeds) == 30
    assert min(seeds) >= perturb.EVAL_SEED_LIMIT
    # The demonstrations' seeds (codepoint x 1000 + index) lie above every DAgger seed.
    assert dagger.dagger_seed(99, 99, 999) < 0x3041 * 1000
    with pytest.raises(ConfigError, match=r"evaluation's seeds stay below 1000000"):
        EvalConfig(seeds=64, first_seed=perturb.EVAL_SEED_LIMIT - 10)
    with pytest.raises(ConfigError, match=r"must stay below 100, 100 and 1000"):
        dagger.dagger_seed(1, 0, 1000)
    with pytest.raises(ConfigError, match=r"at most 99 rounds of 1000 episodes"):
        DaggerConfig(rounds=100)
    with pytest.raises(ConfigError, match=r"leaves no updates before the DAgger rounds"):
        apply_overrides(tiny_config("x"), "dagger.rounds=2", "dagger.steps_per_round=3")


def test_the_run_chooses_the_policy_its_rollouts_completed_most_with(tmp_path):
    cfg = apply_overrides(
        tiny_config("x"), "steps=9", "dagger.rounds=2", "dagger.steps_per_round=3"
    )
    assert dagger.round_starts(cfg) == (3, 6, 9)
    assert dagger.round_starts(apply_overrides(cfg, "dagger.rounds=0")) == ()
    for r, done in enumerate([("1/2", "0/2"), ("2/2", "1/2"), ("2/2", "1/2")], start=1):
        folder = dagger.round_dir(tmp_path, r)
        folder.mkdir(parents=True)
        (folder / dagger.COMPLETE).write_text(json.dumps({"completed": dict(zip("一人", done))}))
    best = dagger.choose(tmp_path, cfg)
    assert best["step"] == 9 and best["checkpoint"] == "ckpt_00000009"  # a tie: the later
    assert best["completed"] == {"3": "1/4", "6": "3/4", "9": "3/4"}
    assert best["completion"] == 0.75
    lo, hi = best["wilson95"]  # 3/4: Wilson's 95 % interval, by hand
    z, n, p = 1.96, 4, 0.75
    mid, half = (p + z * z / (2 * n)), z * ((p * (1 - p) + z * z / (4 * n)) / n) ** 0.5
    assert (lo, hi) == pytest.approx(
        ((mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)), abs=1e-4
    )
    assert json.loads((tmp_path / checkpoint.BEST_FILE).read_text()) == best
    assert dagger.choose_step({3: 1, 6: 4, 9: 3}) == 6
    with pytest.raises(ValueError, match="no scored checkpoint"):
        dagger.choose_step({})


def test_rounds_across_processes_are_refused_before_anything_is_written(monkeypatch, tmp_path):
    cfg = apply_overrides(
        tiny_config("x"), "steps=9", "dagger.rounds=1", "dagger.steps_per_round=3"
    )
    monkeypatch.setattr(rounds.jax, "process_count", lambda: 2)
    with pytest.raises(ConfigError, match=r"dagger.rounds=1: .* one process, not 2"):
        rounds.train_all(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _PolicyState:
    pen_down: jax.Array


class _Obs:
    def __init__(self, pose_7, step):
        self.pose_7, self.compression, self.step = pose_7, jnp.float32(0.0), step


def _labeled(pen_xy=(0.0, 0.0)):
    """One step of the labeled planner around a policy that always sends the same pose, the
    pen `pen_xy` (m) off the plan's first pose."""
    T = 10
    pose = np.tile(np.array([0.4, 0.0, 0.02, 1, 0, 0, 0], np.float32), (T, 1))
    pose[:, 0] += 0.001 * np.arange(T)
    ref = feedback.Reference(
        jnp.asarray(pose), jnp.zeros(T, bool), jnp.asarray(pose[:, :3]), jnp.asarray(pose[:, 3:]),
        jnp.float32(0.0015), jnp.int32(T - 1),
    )  # fmt: skip
    refs = jax.tree.map(lambda x: x[None], ref)
    es = jax.tree.map(lambda x: x[0], feedback.initial_state(refs, pose[:1]))
    policy_target = jnp.asarray([0.3, 0.1, 0.05, 1, 0, 0, 0], jnp.float32)

    def policy(state, obs):
        return policy_target, _PolicyState(jnp.bool_(True))

    state = dagger.LabeledState(
        policy=_PolicyState(jnp.bool_(False)), expert=es,
        trace=dagger.Trace(es.trace, jnp.bool_(False)),
    )  # fmt: skip
    planner = dagger.labeled_planner(policy)
    obs = _Obs(jnp.asarray(pose[0]).at[:2].add(jnp.asarray(pen_xy, jnp.float32)), jnp.int32(0))
    sent, new = jax.jit(lambda st, p, k: planner(st, _Obs(p, k)))(state, obs.pose_7, obs.step)
    return np.asarray(sent), new, np.asarray(policy_target), pose


def test_the_policy_drives_and_the_expert_labels():
    sent, new, target, pose = _labeled()
    np.testing.assert_array_equal(sent, target)  # the policy's command is executed
    np.testing.assert_allclose(np.asarray(new.trace.label.pose_7), pose[1], atol=1e-6)
    # The expert's pen (up: the plan is lifted) is traced as the label; the clock counts the
    # policy's press.
    assert not bool(new.trace.label.down)
    assert bool(new.trace.clock_down) and bool(new.policy.pen_down)


@pytest.mark.slow
def test_rounds_grow_the_data_and_resume_exactly(demos_dir, tmp_path):
    cfg = apply_overrides(
        tiny_config(demos_dir), "steps=9", "dagger.rounds=1", "dagger.episodes=2",
        "dagger.steps_per_round=3", "ckpt_every=100", "keep_checkpoints=0",
    )  # fmt: skip
    engine = world_engine.Engine(
        scene.load_model(),
        world_engine.RolloutConfig(render=render.RenderConfig(16, 16, shadows=False)),
    )
    straight = rounds.train_all(cfg, tmp_path / "a", progress=False, engine=engine)
    round1 = dagger.round_dir(straight.run_dir, 1)
    meta = json.loads((round1 / dagger.COMPLETE).read_text())
    assert meta["recordings"] == ["04e00_1000.mcap", "04e00_1001.mcap", "04eba_1000.mcap",
                                  "04eba_1001.mcap"]  # fmt: skip
    assert set(meta["completed"]) == {"一", "人"} and meta["completed"]["一"].endswith("/2")
    assert meta["step"] == 6  # round 1 rolls out the plain run's policy
    # After the last round's updates, round 2's rollouts score the final policy, and the run
    # chooses between the two by them.
    final = json.loads((dagger.round_dir(straight.run_dir, 2) / dagger.COMPLETE).read_text())
    assert final["step"] == 9
    best = json.loads((straight.run_dir / checkpoint.BEST_FILE).read_text())
    assert best["step"] == dagger.choose_step(
        {6: int(meta["completed"]["一"][0]) + int(meta["completed"]["人"][0]),
         9: int(final["completed"]["一"][0]) + int(final["completed"]["人"][0])}
    )  # fmt: skip
    assert checkpoint.resolve_policy(straight.run_dir).name == best["checkpoint"]
    recs = dagger.round_recordings(straight.run_dir, 1, cfg.data.characters)
    demo = recs[0][2]
    assert json.loads(demo.extra["dagger"])["seed"] >= perturb.EVAL_SEED_LIMIT
    assert demo.steps == int(
        np.ceil(1.25 * dagger.references(engine, "一", dagger.glyphs.WritingBox())[0][0].num_steps)
    )
    label, flags = data_demo.expert_command(demo), data_demo.clock_pen_down(demo)
    assert label.shape == (demo.steps, 7) and flags.shape == (demo.steps,)
    assert straight.step == 9 and straight.report is not None

    # Stopped inside the round's updates, then resumed: the same weights, the rollouts kept.
    part = rounds.train_all(cfg, tmp_path / "b", stop_at=7, progress=False, engine=engine)
    assert part.step == 7
    mtime = (dagger.round_dir(part.run_dir, 1) / dagger.COMPLETE).stat().st_mtime
    done = rounds.train_all(cfg, resume=part.run_dir, progress=False, engine=engine)
    assert done.step == 9
    assert (dagger.round_dir(part.run_dir, 1) / dagger.COMPLETE).stat().st_mtime == mtime
    assert (part.run_dir / checkpoint.BEST_FILE).is_file()
    with pytest.raises(ConfigError, match="nothing left to train"):
        rounds.train_all(cfg, resume=part.run_dir, progress=False, engine=engine)
    # A finished run from before the choice: resuming rolls out the final policy and chooses.
    (part.run_dir / checkpoint.BEST_FILE).unlink()
    shutil.rmtree(dagger.round_dir(part.run_dir, 2))
    again = rounds.train_all(cfg, resume=part.run_dir, progress=False, engine=engine)
    assert again.step == 9 and (part.run_dir / checkpoint.BEST_FILE).is_file()
    a = checkpoint.load_checkpoint(straight.run_dir).params
    b = checkpoint.load_checkpoint(done.run_dir).params
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


def test_a_policy_far_off_its_path_is_labelled_back_at_the_plans_speed():
    """The label of a pen 50 mm off the plan moves it from where it is by the plan's own step
    plus at most `max_return`, towards the path (a jump would ask for 50 mm)."""
    _, new, _, pose = _labeled(pen_xy=(0.03, 0.04))
    label = np.asarray(new.trace.label.pose_7)
    pen = pose[0, :2] + np.array([0.03, 0.04])
    lead = pose[1, :2] - pose[0, :2]  # the plan's own step (its tips are its poses here)
    back = label[:2] - pen - lead
    np.testing.assert_allclose(
        np.linalg.norm(back), feedback.FeedbackConfig().max_return, rtol=1e-5
    )
    np.testing.assert_allclose(back / np.linalg.norm(back), [-0.6, -0.8], atol=1e-5)


def _one_plan():
    model = scene.load_model()
    return expert.plan(
        glyphs.load_glyph("あ"), glyphs.WritingBox(), start_tip_3=cell.home_tip(model),
        paper_z=cell.paper_z(model),
    )  # fmt: skip


def test_stroke_spans_tile_the_plan_by_its_strokes():
    plan = _one_plan()
    spans = jax.tree.map(np.asarray, dagger.stroke_spans(plan.pen_down_T))
    S = int(plan.stroke_T.max()) + 1
    assert spans.lo_S.shape == (S + 1,) and spans.lo_S[0] == 0
    assert spans.hi_S[-1] == plan.num_steps - 1
    np.testing.assert_array_equal(spans.lo_S[1:], spans.hi_S[:-1] + 1)
    for s in range(S):  # each turn holds its whole stroke
        pressed = np.flatnonzero(plan.pen_down_T & (plan.stroke_T == s))
        assert (spans.press_S[s], spans.end_S[s]) == (pressed[0], pressed[-1])
    assert not plan.pen_down_T[spans.lo_S[S] :].any()


def test_the_guide_window_is_a_no_op_on_the_experts_own_states():
    """On the expert's own clock the phase (the step) is inside its turn and never sent back."""
    plan = _one_plan()
    spans = dagger.stroke_spans(plan.pen_down_T)
    clock = strokes.init_clock()
    window = jax.jit(dagger.guide_window)
    for t in range(plan.num_steps):
        clock = strokes.advance(clock, plan.pen_down_T[t], t)
        lo, hi, phase = window(spans, clock, jnp.int32(t))
        assert int(lo) <= t <= int(hi) and int(phase) == t


def test_the_guide_window_follows_the_learners_clock():
    """A clock a stroke ahead of the phase moves the window there; a stroke the clock has not
    seen written (the pen up, the phase past its last press) sends the phase back to it."""
    plan = _one_plan()
    spans = dagger.stroke_spans(plan.pen_down_T)
    zero = jnp.int32(0)
    ahead = strokes.StrokeClock(jnp.int32(2), zero, zero, jnp.int32(5), zero)
    lo, hi, phase = dagger.guide_window(spans, ahead, jnp.int32(120))
    assert (int(lo), int(hi), int(phase)) == (int(spans.lo_S[2]), int(spans.hi_S[2]), 120)
    skipped = strokes.StrokeClock(jnp.int32(1), zero, zero, jnp.int32(5), zero)
    past = int(spans.end_S[1]) + 1
    _, _, phase = dagger.guide_window(spans, skipped, jnp.int32(past))
    assert int(phase) == int(spans.press_S[1]) - 1
    wrote = dataclasses.replace(skipped, wrote=jnp.int32(1))  # written: it goes on
    assert int(dagger.guide_window(spans, wrote, jnp.int32(past))[2]) == past
    beyond = strokes.StrokeClock(jnp.int32(9), zero, zero, zero, zero)  # extra presses
    assert int(dagger.guide_window(spans, beyond, jnp.int32(300))[1]) == plan.num_steps - 1
