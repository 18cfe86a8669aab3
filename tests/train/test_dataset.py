"""The device dataset: windows, targets, split, normalization, stroke guides."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_train import CHARS, PHYSICS, SIZE, T, fake_demo, tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.data import demo as data_demo
from calligrax.data import generate, recordings
from calligrax.errors import ConfigError, RecordingError, UnknownCharacterError
from calligrax.policy import normalize
from calligrax.task import glyphs
from calligrax.train import dataset as train_dataset
from calligrax.train.config import (
    DataConfig,
)

# --------------------------------------------------------------------------------------- data


def test_windows_repeat_the_first_frame_before_the_start():
    # Two demos of 4 frames (global frames 0-3 and 4-7); frame k has value k everywhere.
    n = 8
    data = train_dataset.DeviceData(
        frames_NxHxWx3=jnp.broadcast_to(
            jnp.arange(n, dtype=jnp.uint8)[:, None, None, None], (n, 2, 2, 3)
        ),
        pose_Nx7=jnp.broadcast_to(jnp.arange(n, dtype=jnp.float32)[:, None], (n, 7)),
        target_Nx7=jnp.broadcast_to(100 + jnp.arange(n, dtype=jnp.float32)[:, None], (n, 7)),
        pen_down_N=jnp.asarray([0, 1, 0, 0, 0, 0, 1, 0], jnp.float32),
        time_N=jnp.arange(n, dtype=jnp.float32),
        start_N=jnp.array([0, 0, 0, 0, 4, 4, 4, 4], jnp.int32),
        char_N=jnp.array([0, 0, 0, 0, 1, 1, 1, 1], jnp.int32),
        guide_N=jnp.zeros(n, jnp.int32),
        guides_CxSxGxG=jnp.stack([jnp.zeros((1, 2, 2)), jnp.ones((1, 2, 2))]),
        along_CxSxGxG=jnp.broadcast_to(jnp.asarray([[0.0, 10.0], [20.0, 30.0]]), (2, 1, 2, 2)),
        progress_N=jnp.asarray([0, 0, 9, 0, 0, 25, 0, 0], jnp.float32),
        norm=normalize.Normalization(pose_mean_3=jnp.zeros(3), pose_std_3=jnp.full(3, 0.01)),
    )
    batch = jax.jit(train_dataset.gather_batch, static_argnums=2)(
        data, jnp.array([0, 2, 5], jnp.int32), 3
    )
    # The glimpse's position is the last input pose's, over the box (x = 0.01 k m here).
    np.testing.assert_allclose(
        batch.pen_uv_Bx2, normalize.glimpse_uv(data.norm, batch.pose_BxTx7[:, -1]), atol=1e-6
    )
    # Without glimpse_ahead the glimpse samples the guide itself.
    np.testing.assert_array_equal(batch.glimpse_BxGxG, batch.glyph_BxGxG)
    # With glimpse_ahead, the guide cut to [progress - 1, progress + ahead] of "along".
    ahead = jax.jit(train_dataset.gather_batch, static_argnums=(2, 3))(
        data, jnp.array([2, 5]), 3, 12.0
    )
    np.testing.assert_array_equal(ahead.glimpse_BxGxG[0], [[0, 0], [0, 0]])  # char 0: no ink
    np.testing.assert_array_equal(ahead.glimpse_BxGxG[1], [[0, 0], [0, 1]])  # 30 in [24, 37]
    np.testing.assert_array_equal(batch.time_BxT, [[0, 0, 0], [0, 1, 2], [4, 4, 5]])
    np.testing.assert_array_equal(batch.pose_BxTx7[:, :, 0], [[0, 0, 0], [0, 1, 2], [4, 4, 5]])
    np.testing.assert_allclose(batch.image_BxTxHxWx3[2, :, 0, 0, 0], np.array([4, 4, 5]) / 255)
    np.testing.assert_array_equal(batch.next_pose_Bx7[:, 0], [101, 103, 106])  # the targets
    np.testing.assert_array_equal(batch.next_pen_down_B, [1, 0, 1])
    np.testing.assert_allclose(batch.next_image_BxHxWx3[:, 0, 0, 0], np.array([1, 3, 6]) / 255)
    np.testing.assert_array_equal(batch.glyph_BxGxG[:, 0, 0], [0, 0, 1])
    assert batch.aim_Bx3 is None  # no paths: no aim
    # With the strokes' paths (ModelConfig.aim): character 1's stroke runs down u = 0.3 over
    # v in [0, 1], 100 units long; frame 5's progress 25 is at v = 0.25.
    path_M = np.stack([np.full(256, 0.3), np.linspace(0.0, 1.0, 256)], 1)
    aimed = dataclasses.replace(
        data,
        paths_CxSxMx2=jnp.asarray(np.stack([np.zeros_like(path_M), path_M])[:, None], jnp.float32),
        lengths_CxS=jnp.asarray([[0.0], [100.0]], jnp.float32),
    )
    got = jax.jit(train_dataset.gather_batch, static_argnums=(2, 3))(
        aimed, jnp.array([2, 5]), 3, 12.0
    ).aim_Bx3
    tip_Bx2 = np.asarray(normalize.glyph_uv(data.norm, batch.pose_BxTx7[1:, -1]))
    np.testing.assert_array_equal(got[0], [0, 0, 0])  # character 0 has no stroke there
    np.testing.assert_allclose(got[1, :2], 4 * (np.array([0.3, 0.25]) - tip_Bx2[1]), atol=1e-5)
    assert got[1, 2] == 1.0


def test_targets_are_the_expert_command(dataset):
    norm = dataset.norm
    command = normalize.pose_out(norm, dataset.device.target_Nx7)
    measured = normalize.pose_out(norm, dataset.device.pose_Nx7)
    np.testing.assert_allclose(command[:, 0] - measured[:, 0], 0.001, atol=1e-6)  # its 1 mm lead
    np.testing.assert_allclose(command[:, 1:], measured[:, 1:], atol=1e-6)
    # Pen-down labels from the metadata; the press height is the commanded one where pressed.
    np.testing.assert_array_equal(dataset.device.pen_down_N[:T], [3 <= k < 8 for k in range(T)])
    train_cmd = [data_demo.expert_command(fake_demo(c, i))[3:8, 2] for c in CHARS for i in (1, 2)]
    assert dataset.norm.press_z == pytest.approx(float(np.mean(train_cmd)), rel=1e-6)
    # The press compression is the measured one where pressed.
    assert dataset.norm.press_compression == pytest.approx(0.0015, rel=1e-6)


def test_a_demonstration_without_the_command_is_refused_by_name(tmp_path):
    demo = dataclasses.replace(fake_demo("一", 0), extra={})
    with pytest.raises(ConfigError, match="no expert command.*calligrax.demos --force"):
        train_dataset.build_dataset([("一", 0, demo)], tiny_config(tmp_path))
    no_pen = dict(fake_demo("一", 0).extra)
    del no_pen["expert_pen_down_T"]
    with pytest.raises(ConfigError, match="no expert pen-down flags.*model.pen_head=false"):
        train_dataset.build_dataset(
            [("一", 0, dataclasses.replace(demo, extra=no_pen))], tiny_config(tmp_path)
        )
    bad = dataclasses.replace(fake_demo("一", 0), extra={"expert_pose_Tx7": "[[1, 2]]"})
    with pytest.raises(ConfigError, match="expected \\(12, 7\\)"):
        train_dataset.build_dataset([("一", 0, bad)], tiny_config(tmp_path))


def test_dataset_split_normalization_and_indices(dataset):
    refs = dataset.demos
    assert [(r.char, r.index, r.split) for r in refs] == [
        (c, i, "val" if i == 0 else "train") for c in CHARS for i in range(3)
    ]
    # Training samples end at t in [0, T-2] of the training demos only.
    expect = np.concatenate(
        [np.arange(r.start, r.start + T - 1) for r in refs if r.split == "train"]
    )
    np.testing.assert_array_equal(np.asarray(dataset.train_idx_M), expect)
    train_poses = np.concatenate([fake_demo(c, i).pose_Tx7 for c in CHARS for i in (1, 2)])
    np.testing.assert_allclose(dataset.norm.pose_mean_3, train_poses[:, :3].mean(0), rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(dataset.device.time_N[:3]), np.array([0, 0.05, 0.1]) / 10, rtol=1e-6
    )
    glyph = np.asarray(dataset.device.guides_CxSxGxG)
    assert glyph.shape == (len(CHARS), 1, SIZE, SIZE)  # whole-glyph model: one guide
    np.testing.assert_array_equal(dataset.device.guide_N, 0)
    for c, g in zip(CHARS, glyph[:, 0], strict=True):  # ink = 1 - paper brightness
        ref = glyphs.render_reference(glyphs.load_glyph(c), size_px=SIZE).astype(np.float32)
        np.testing.assert_allclose(g, 1 - ref / 255, atol=1e-6)
        assert g.max() > 0.2 and g.min() == 0


def test_stroke_guided_dataset_conditions_each_frame_on_its_stroke(demos_dir):
    data = train_dataset.load_dataset(
        tiny_config(demos_dir, o="model.stroke_guide=true", p="model.pen_head=true"),
        progress=False,
    ).device
    # Pressed at frames 3-7, up from 8: the second stroke's turn begins at the third lifted
    # frame, 10 (INPUT_RULES.up_steps = 3), and the time input restarts there.
    np.testing.assert_array_equal(data.guide_N[:T], [0] * 10 + [1, 1])
    seconds = np.r_[np.arange(10), 0, 1] / 20.0
    np.testing.assert_allclose(np.asarray(data.time_N[:T]), seconds / 10, rtol=1e-6, atol=1e-9)
    # Guides: 人 has 2 strokes -> 3 slots each; 一's second and third are blank.
    guides = np.asarray(data.guides_CxSxGxG)
    assert guides.shape == (2, 3, SIZE, SIZE)
    assert guides[0, 0].max() > 0.1 and guides[0, 1:].max() == 0  # thin at 16 px
    assert guides[1, 1].max() > 0.1 and guides[1, 2].max() == 0
    batch = jax.jit(train_dataset.gather_batch, static_argnums=2)(data, jnp.asarray([9, 10]), 3)
    np.testing.assert_array_equal(batch.glyph_BxGxG, guides[0, [0, 1]])


def test_image_size_mismatch_is_refused(demos_dir):
    cfg = tiny_config(demos_dir, o="model.image_size=32")
    with pytest.raises(ConfigError, match=r"16x16 images; model.image_size=32"):
        train_dataset.load_dataset(cfg, progress=False)


def test_a_recording_of_another_character_is_refused_by_name(demos_dir, tmp_path):
    mislabeled = tmp_path / "mislabeled"
    mislabeled.mkdir()
    for i in range(3):
        for c in CHARS:  # 人's files hold 一
            src = data_demo.demo_path(demos_dir, "一", i)
            data_demo.demo_path(mislabeled, c, i).write_bytes(src.read_bytes())
    cfg = tiny_config(mislabeled)
    with pytest.raises(RecordingError, match=r"04eba_000.mcap: holds '一' \(04e00\) but its name"):
        train_dataset.load_dataset(cfg, progress=False)


def test_an_unknown_character_is_refused_before_anything_is_generated(tmp_path, capsys):
    cfg = tiny_config(tmp_path / "nothing", c="data.characters=一Ω")
    with pytest.raises(UnknownCharacterError, match="U\\+03A9"):
        train_dataset.ensure_demos(cfg.data, progress=False)
    assert "generating" not in capsys.readouterr().out
    assert not (tmp_path / "nothing").exists()


def test_demonstrations_of_other_dart_noise_are_refused_in_one_line(demos_dir):
    cfg = tiny_config(demos_dir)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, dart_noise_mm=2.0))
    with pytest.raises(
        ConfigError,
        match=r"04e00_000.mcap: made with DART noise none, but the config asks for "
        r'\{"drift_m": 0.002.*data.dart_noise_mm=2.*point data.demos at another folder',
    ):
        train_dataset.load_dataset(cfg, progress=False)
    with pytest.raises(ConfigError, match=r"data.dart_holds=1.5: must be in \[0, 1\) per step"):
        DataConfig(dart_holds=1.5)


def _write_fake_demos(folder, edit_extra) -> None:
    """The tiny config's fake demonstrations, each one's metadata `edit_extra(c, i, extra)`."""
    for c in CHARS:
        for i in range(3):
            demo = fake_demo(c, i)
            demo = dataclasses.replace(demo, extra=edit_extra(c, i, demo.extra))
            recordings.write_demo(data_demo.demo_path(folder, c, i), demo)


@pytest.mark.parametrize("field", ["max_return", "revision"])
def test_dart_demonstrations_of_another_feedback_expert_are_refused(tmp_path, field):
    """DART labels made by an older feedback expert (another `FeedbackConfig`, or another
    `feedback.REVISION`) are not mixed in."""
    cfg = tiny_config(tmp_path)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, dart_noise_mm=2.0))
    meta = generate.noise_meta(train_dataset.dart_noise(cfg.data))
    old = {**json.loads(meta["feedback"]), field: 1}
    _write_fake_demos(
        tmp_path,
        lambda c, i, extra: {
            **extra,
            "dart_noise": meta["dart_noise"],
            "feedback": json.dumps(old),
        },
    )
    with pytest.raises(
        ConfigError,
        match=r"04e00_000.mcap: its labels come from the feedback "
        r"expert .*regenerate the folder with python -m calligrax.demos --force --characters "
        r".* --noise 2 --holds 0 --start 1 --out ",
    ):
        train_dataset.load_dataset(cfg, progress=False)
    path = data_demo.demo_path(tmp_path, CHARS[0], 0)
    assert generate._kind(path) != generate.kind_of_noise(
        train_dataset.dart_noise(cfg.data), PHYSICS
    )


def test_demonstrations_of_other_physics_are_refused_in_one_line(tmp_path):
    """A recording made under another physics step (or before physics was recorded) is stale."""
    cfg = tiny_config(tmp_path)
    _write_fake_demos(
        tmp_path,
        lambda c, i, extra: {
            k: v for k, v in extra.items() if k != "physics" or (c, i) != ("人", 2)
        },
    )
    with pytest.raises(
        ConfigError,
        match=r"04eba_002.mcap: recorded under the physics \(unrecorded, older\), not the scene's "
        r'\{"timestep": 0.002.*regenerate the folder with python -m calligrax.demos --force '
        r"--characters 一人 --per-character 3 --out ",
    ):
        train_dataset.load_dataset(cfg, progress=False)
