"""`calligrax.demos`: its arguments are checked before any rollout; DART's demonstrations."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from tiny_train import fake_demo

from calligrax.data import demo as data_demo
from calligrax.data import folders, generate, recordings
from calligrax.errors import ConfigError, RecordingError
from calligrax.task import dart, expert, glyphs
from calligrax.world import cell, render, scene
from calligrax.world import engine as world_engine


def test_arguments_are_refused_before_any_rollout(tmp_path):
    with pytest.raises(ConfigError, match=r"--characters is empty: give one or more"):
        generate.generate("", 1, tmp_path / "d")
    for n in (0, 1001, 10**20):
        with pytest.raises(ConfigError, match=rf"--per-character {n}: must be in \[1, 1000\]"):
            generate.generate("一", n, tmp_path / "d")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match=r"--out .*file exists and is not a folder"):
        generate.generate("一", 1, tmp_path / "file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.fixture(scope="module")
def small_engine():
    return world_engine.Engine(
        scene.load_model(),
        world_engine.RolloutConfig(render=render.RenderConfig(24, 24, shadows=False)),
    )


def test_dart_demonstrations_record_the_experts_label_not_its_noisy_execution(
    small_engine, tmp_path
):
    model = small_engine.model
    plan = expert.plan(
        glyphs.load_glyph("一"), glyphs.WritingBox(), expert.sample_style(generate.style_seed("一", 0)),
        start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model),
    )  # fmt: skip
    seeds = np.asarray([generate.style_seed("一", 0)], np.int32)
    pert = small_engine.perturbations(seeds, 0.0, 0.0)
    quiet = dataclasses.replace(pert, tracking_noise_std=np.zeros(1, np.float32))
    # Its own noise-free states: the label is the plan's command, the phase the step.
    result, [(command, down)] = generate.dart_rollout(
        small_engine, [plan], seeds, quiet, dart.NoiseConfig(), progress=False
    )
    T = plan.num_steps
    assert len(command) == T
    np.testing.assert_array_equal(result.trace.phase[0, 1:T], np.arange(T - 1))
    np.testing.assert_allclose(command[1:, :2], plan.pose_Tx7[1:, :2], atol=1e-6)
    np.testing.assert_allclose(command[1:, 3:], plan.pose_Tx7[1:, 3:], atol=1e-6)
    np.testing.assert_array_equal(down, plan.pen_down_T)

    noise = dart.NoiseConfig(drift_m=0.002, hold_rate=0.05)
    [path] = generate.generate("一", 1, tmp_path, progress=False, engine=small_engine, noise=noise)
    demo = recordings.read_demo(path)
    assert json.loads(demo.extra["dart_noise"])["drift_m"] == 0.002
    label = data_demo.expert_command(demo)
    assert 0.95 * T <= demo.steps <= int(np.ceil(generate.DART_LENGTH * T))
    # The pen went where the noisy execution sent it, off the path by about the drift; the
    # label is the expert's correction from there.
    off = np.linalg.norm(demo.pose_Tx7[1:, :2] - label[1:, :2], axis=1)
    assert 0.001 < np.median(off) < 0.01
    # (35 of the plan's 38 pressed steps: the drift pushes the pen ahead near the stroke's end.)
    assert data_demo.expert_pen_down(demo).sum() >= plan.pen_down_T.sum() - 4
    # The execution starts from the seed's evaluation-spread initial joints, not from home.
    offset = small_engine.perturbations(seeds, 0.0, 1.0, ("initial_joints",)).qpos0_offset_7
    home = np.asarray(result.qpos_BxTx7[0, 0])  # the noise-free run above starts at home
    np.testing.assert_allclose(demo.qpos_Tx7[0] - home, np.asarray(offset[0]), atol=0.02)
    assert np.abs(demo.qpos_Tx7[0] - home).max() > 0.02
    # The same folder asked for plain demonstrations is refused, not silently regenerated.
    with pytest.raises(ConfigError, match=r"made another way .*pass --force"):
        generate.generate("一", 1, tmp_path, progress=False, engine=small_engine)
    # ... and so is a scene of other physics.
    physics = world_engine.physics_meta(small_engine.model, small_engine.cfg)
    assert generate._kind(path) == generate.kind_of_noise(noise, physics)
    other = physics.replace('"iterations": ', '"iterations": 1')
    assert generate._kind(path) != generate.kind_of_noise(noise, other)


@pytest.mark.slow
def test_demonstrations_of_several_characters_compile_once(small_engine, tmp_path):
    """Every character's plans are padded to the longest of all (a compilation each would cost
    about a minute on the 2-core CPU); each demonstration keeps its own plan's length."""

    def compilations() -> int:
        fns = small_engine._compiled
        return fns[1]._cache_size() if fns else 0  # the jitted chunk's

    before = compilations()
    paths = generate.generate("一人", 1, tmp_path, progress=False, engine=small_engine)
    assert compilations() - before <= 1  # one per character before: 2
    model = small_engine.model
    for path, char in zip(paths, "一人", strict=True):
        demo = recordings.read_demo(path)
        plan = expert.plan(
            glyphs.load_glyph(char), glyphs.WritingBox(),
            expert.sample_style(generate.style_seed(char, 0)),
            start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model),
        )  # fmt: skip
        assert demo.char == char and demo.steps == plan.num_steps
        np.testing.assert_array_equal(data_demo.expert_pen_down(demo), plan.pen_down_T)


def _write(folder, char, index, noise=None, feedback_meta=None):
    """A fake demonstration of `char`: plain, or DART's with `noise` (and another feedback)."""
    demo = fake_demo(char, index)
    if noise is not None:
        meta = generate.noise_meta(noise)
        extra = {**demo.extra, **meta, "feedback": feedback_meta or meta["feedback"]}
        demo = dataclasses.replace(demo, extra=extra)
    return recordings.write_demo(data_demo.demo_path(folder, char, index), demo)


def test_recordings_of_another_kind_are_never_replaced_silently(tmp_path):
    plain = tmp_path / "plain"
    paths = [_write(plain, "一", i) for i in range(2)]
    before = {p: p.read_bytes() for p in paths}
    noise = dart.NoiseConfig(drift_m=0.002)
    with pytest.raises(ConfigError, match=r"--out .*plain holds 2 of these demonstrations made "
                       r"another way \(e.g. 04e00_000.mcap: plain .*this command makes DART noise "
                       r".*pass --force to replace them"):  # fmt: skip
        generate.generate("一", 2, plain, noise=noise, progress=False)
    with pytest.raises(ConfigError, match=r"holds 2 demonstration\(s\) of another kind that this "
                       r"command does not make .*choose another --out"):  # fmt: skip
        generate.generate("人", 1, plain, noise=noise, force=True, progress=False)
    # Another noise, or another feedback expert, is another kind too.
    other = tmp_path / "dart"
    _write(other, "一", 0, dart.NoiseConfig(drift_m=0.001))
    _write(other, "一", 1, noise, feedback_meta='{"revision": 0}')
    for i in (0, 1):
        with pytest.raises(ConfigError, match=rf"04e00_00{i}.mcap: DART noise .*--force"):
            generate.generate("一", 2, other, noise=noise, progress=False)
        (other / f"04e00_00{i}.mcap").unlink()
    # The same kind is kept as it is, with nothing to generate.
    assert generate.generate("一", 2, plain, progress=False) == paths
    assert {p: p.read_bytes() for p in paths} == before and len(list(plain.iterdir())) == 2


def test_data_check_reports_a_folder_that_mixes_kinds(tmp_path):
    _write(tmp_path, "一", 0)
    _write(tmp_path, "一", 1, dart.NoiseConfig(drift_m=0.002))
    with pytest.raises(RecordingError, match=r"mixes 2 kinds of demonstrations: 1 plain .*\(e.g. "
                       r"04e00_000.mcap\); 1 DART noise .*\(e.g. 04e00_001.mcap\)"):  # fmt: skip
        folders.check_dir(tmp_path)
    (tmp_path / "04e00_000.mcap").unlink()
    assert folders.check_dir(tmp_path)[-1].startswith("ok: 1 files")
