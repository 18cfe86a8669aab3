"""Training: config, data windows, the jitted step (compiles once), NaN guard, exact resume,
run folders, the offline report and the loss-curve PNG, on a tiny model and tiny fake data."""

from __future__ import annotations

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import WHOLE_GLYPH

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli, geometry
from calligrax.data import demo as data_demo
from calligrax.data import recordings
from calligrax.errors import CheckpointError, ConfigError
from calligrax.policy import loss, model, normalize
from calligrax.policy.config import ModelConfig
from calligrax.task import glyphs
from calligrax.train import checkpoint, offline
from calligrax.train import dataset as train_dataset
from calligrax.train import run as train_run
from calligrax.train import step as train_step
from calligrax.train.config import (
    DataConfig,
    OptimConfig,
    TrainConfig,
    apply_overrides,
    available_configs,
    config_from_dict,
    config_to_dict,
    parse_override,
    resolve_config,
)
from calligrax.viz import plots

CHARS = "一人"
T = 12
SIZE = 16


def tiny_config(tmp_path, **overrides) -> TrainConfig:
    cfg = TrainConfig(
        data=DataConfig(
            demos=str(tmp_path), characters=CHARS, per_character=3, val_per_character=1,
            val_windows=8,
        ),
        model=ModelConfig(
            image_size=SIZE, channels=(4, 8), fpn_channels=4, glyph_size=SIZE,
            glyph_channels=(4,), glyph_dim=4, encoder_hidden=8, latent_dim=4, lstm_hidden=8,
            decoder_hidden=8, window=3, **WHOLE_GLYPH,
        ),
        optim=OptimConfig(lr=3e-3, warmup_steps=2),
        steps=6, batch_size=4, log_every=1, ckpt_every=3, eval_every=3, keep_checkpoints=0,
        name="tiny",
    )  # fmt: skip
    return apply_overrides(cfg, *overrides.values()) if overrides else cfg


def fake_demo(char: str, index: int) -> data_demo.Demo:
    rng = np.random.default_rng(ord(char) + 7 * index)
    xyz = np.array([0.42, 0.0, 0.01]) + np.cumsum(rng.normal(0, 0.002, (T, 3)), axis=0)
    quat = rng.normal(0, 0.05, (T, 4)) + [1, 0, 0, 0]
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pose = np.concatenate([xyz, quat], axis=1).astype(np.float32)
    command = pose + np.array([0.001, 0, 0, 0, 0, 0, 0], np.float32)  # a lead of 1 mm in x
    return data_demo.Demo(
        char=char, style_seed=index, perturbation_seed=0, lighting_scale=0.0, pose_scale=0.0,
        control_hz=20.0,
        pose_Tx7=pose,
        image_TxHxWx3=rng.integers(0, 256, (T, SIZE, SIZE, 3), dtype=np.uint8),
        qpos_Tx7=np.zeros((T, 7), np.float32), canvas_HxW=np.full((8, 8), 255, np.uint8),
        version="test",
        extra={
            "expert_pose_Tx7": json.dumps(command.tolist()),
            "expert_pen_down_T": "".join("1" if 3 <= k < 8 else "0" for k in range(T)),
        },
    )  # fmt: skip


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos")
    for c in CHARS:
        for i in range(3):
            recordings.write_demo(data_demo.demo_path(path, c, i), fake_demo(c, i))
    return path


@pytest.fixture(scope="module")
def dataset(demos_dir):
    return train_dataset.load_dataset(tiny_config(demos_dir), progress=False)


@pytest.fixture(scope="module")
def straight(demos_dir, dataset, tmp_path_factory):
    """Six steps straight through."""
    run_dir = tmp_path_factory.mktemp("runs") / "straight"
    result = train_run.run(tiny_config(demos_dir), run_dir, progress=False, dataset=dataset)
    return result


# ------------------------------------------------------------------------------------- config


def test_config_round_trip_through_json():
    cfg = resolve_config(["full"], ["model.window=4", "augment.pose=false", "name=x"])
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(d) == cfg
    assert cfg.model.window == 4 and cfg.augment.pose is False and cfg.name == "x"
    assert cfg.model.channels == (32, 64, 128, 256)


def test_overrides_parse_with_the_field_type():
    cfg = apply_overrides(
        TrainConfig(),
        "model.latent_dim=32",
        "model.channels=4,8",
        "model.glyph_channels=[2, 4, 8]",
        "optim.lr=2e-4",
        "model.bidirectional=0",
        "data.characters=永",
    )
    assert cfg.model.latent_dim == 32 and cfg.model.channels == (4, 8)
    assert cfg.model.glyph_channels == (2, 4, 8)
    assert cfg.optim.lr == 2e-4 and cfg.model.bidirectional is False
    assert cfg.data.characters == "永"
    assert TrainConfig().model.latent_dim == ModelConfig().latent_dim  # untouched


def test_bad_overrides_name_the_field():
    base = TrainConfig()
    with pytest.raises(ConfigError, match=r"'model\.latnt_dim'.*latent_dim"):
        apply_overrides(base, "model.latnt_dim=3")
    with pytest.raises(ConfigError, match=r"'stepz'.*steps"):
        apply_overrides(base, "stepz=3")
    with pytest.raises(ConfigError, match=r"model\.latent_dim='abc': expected an int"):
        apply_overrides(base, "model.latent_dim=abc")
    with pytest.raises(ConfigError, match=r"augment\.pose='maybe': expected true or false"):
        apply_overrides(base, "augment.pose=maybe")
    with pytest.raises(ConfigError, match=r"model is a section"):
        apply_overrides(base, "model=3")
    with pytest.raises(ConfigError, match=r"encoder='vit'.*fpn"):
        apply_overrides(base, "model.encoder=vit")
    with pytest.raises(ConfigError, match="field=value"):
        parse_override("steps")
    with pytest.raises(ConfigError, match=r"unknown config 'nope'.*ablation_no_vae.*default.*full"):
        resolve_config(["nope"])


def test_named_configs_are_the_paper_ablations():
    names = set(available_configs())
    assert {"default", "full", "ablation_uni_lstm", "ablation_no_vae", "ablation_resnet",
            "ablation_no_image_aug", "ablation_no_pose_aug"} <= names  # fmt: skip
    default = resolve_config(["default"])
    assert dataclasses.replace(default, name="x") == dataclasses.replace(TrainConfig(), name="x")
    # One default: TrainConfig's model is ModelConfig(); the paper's model is a named config.
    assert default.model == ModelConfig()
    assert resolve_config(["paper"]).model == dataclasses.replace(
        ModelConfig(), window=8, glimpse=False, stroke_guide=False, glimpse_ahead=0.0
    )
    full = resolve_config(["full"]).model
    assert full.channels == (32, 64, 128, 256) and full.blocks_per_stage == 2
    assert full.glimpse and full.stroke_guide and full.glimpse_ahead == 12.0
    expect = {
        "ablation_uni_lstm": ("model", "bidirectional", False),
        "ablation_no_vae": ("model", "variational", False),
        "ablation_resnet": ("model", "encoder", "resnet"),
        "ablation_no_image_aug": ("augment", "image", False),
        "ablation_no_pose_aug": ("augment", "pose", False),
    }
    for name, (section, field, value) in expect.items():
        cfg = resolve_config([name])
        assert getattr(getattr(cfg, section), field) == value, name
        assert cfg.name == name
        # Nothing else differs from the default but the ablated section (and the name).
        for other in ("data", "model", "loss", "augment", "optim"):
            if other != section and not (name == "ablation_no_vae" and other == "loss"):
                assert getattr(cfg, other) == getattr(default, other), (name, other)
    assert resolve_config(["ablation_no_vae"]).loss.kl == 0.0
    stacked = resolve_config(["full", "ablation_uni_lstm"])
    assert stacked.name == "full+ablation_uni_lstm" and not stacked.model.bidirectional
    assert stacked.model.lstm_hidden == full.lstm_hidden


def test_removed_fields_load_at_their_off_value_and_are_refused_otherwise():
    saved = config_to_dict(TrainConfig())
    old = {**saved, "model": {**saved["model"], "stroke_start": False, "stroke_time": "turn",
                              "time_skip": False},
           "augment": {**saved["augment"], "pose_drift_along": 1.0}}  # fmt: skip
    assert config_from_dict(old) == TrainConfig()
    on = {**saved, "model": {**saved["model"], "time_skip": True}}
    with pytest.raises(ConfigError, match=r"model.time_skip=True was removed .*removed-time-skip"):
        config_from_dict(on)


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


def test_targets_are_the_expert_command_or_the_measured_pose(demos_dir, dataset):
    norm = dataset.norm
    command = normalize.pose_out(norm, dataset.device.target_Nx7)
    measured = normalize.pose_out(norm, dataset.device.pose_Nx7)
    np.testing.assert_allclose(command[:, 0] - measured[:, 0], 0.001, atol=1e-6)
    np.testing.assert_allclose(command[:, 1:], measured[:, 1:], atol=1e-6)
    same = train_dataset.load_dataset(
        tiny_config(demos_dir, target="data.target=measured"), progress=False
    )
    np.testing.assert_array_equal(same.device.target_Nx7, same.device.pose_Nx7)
    # Pen-down labels from the metadata; the press height is the commanded one where pressed.
    np.testing.assert_array_equal(dataset.device.pen_down_N[:T], [3 <= k < 8 for k in range(T)])
    train_cmd = [data_demo.expert_command(fake_demo(c, i))[3:8, 2] for c in CHARS for i in (1, 2)]
    assert dataset.norm.press_z == pytest.approx(float(np.mean(train_cmd)), rel=1e-6)


def test_a_demonstration_without_the_command_is_refused_by_name(tmp_path):
    demo = dataclasses.replace(fake_demo("一", 0), extra={})
    with pytest.raises(ConfigError, match="no expert command.*data.target=measured"):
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
    with pytest.raises(ConfigError, match="data.target='plan': must be one of command, measured"):
        DataConfig(target="plan")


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


# --------------------------------------------------------------------------------------- step


def test_train_step_compiles_once_and_donates(demos_dir, dataset):
    cfg = tiny_config(demos_dir)
    step = train_step.TrainStep(cfg, dataset)
    state = train_step.init_state(jax.random.key(0), cfg)
    key = jax.random.key(1)
    before = step.trace_count  # other tests of this process may have compiled it already
    losses = []
    for i in range(5):
        old = state
        state, metrics = step(state, key)
        losses.append(float(metrics["loss"]))
        if i == 0:
            first = step.trace_count
    assert first - before <= 1 and first >= 1
    assert step.trace_count == first  # four more steps, no new trace
    assert int(state.step) == 5
    assert old.params["latent_head"]["w"].is_deleted()  # donated
    assert np.all(np.isfinite(losses)) and len(set(losses)) == 5  # a fresh batch every step


def test_nan_guard_stops_with_the_step_and_term(demos_dir, dataset, tmp_path):
    poisoned = dataclasses.replace(
        dataset,
        device=dataclasses.replace(
            dataset.device, pose_Nx7=dataset.device.pose_Nx7.at[:, 0].set(jnp.nan)
        ),
    )
    with pytest.raises(train_step.TrainingDivergedError, match=r"at step 1: loss=nan.*mae_t=nan"):
        train_run.run(tiny_config(demos_dir), tmp_path / "r", progress=False, dataset=poisoned)
    assert not checkpoint.list_checkpoints(tmp_path / "r")


# ---------------------------------------------------------------------------- run and resume


def test_run_writes_its_folder(straight):
    run_dir = straight.run_dir
    assert straight.trace_count <= 1 and straight.step == 6
    assert json.loads((run_dir / "config.json").read_text())["name"] == "tiny"
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["split"] == "train"] == [1, 2, 3, 4, 5, 6]
    assert [r["step"] for r in records if r["split"] == "val"] == [3, 6]
    assert [p.name for p in checkpoint.list_checkpoints(run_dir)] == [
        "ckpt_00000003",
        "ckpt_00000006",
    ]
    png = cv2.imread(str(run_dir / "loss_curves.png"))
    assert png is not None and png.shape[0] > 100 and png.std() > 0


def test_report_per_character(straight):
    report = json.loads((straight.run_dir / "report.json").read_text())
    for split in ("val", "train"):
        rows = report["offline"][split]
        assert set(rows) == {*CHARS, "all"}
        for row in rows.values():
            assert row["windows"] > 0
            assert row["trans_rmse_mm"] > 0 and 0 <= row["rot_err_deg"] < 180
            assert 0 < row["image_mse"] < 1
    # One validation demo per character, T - 1 windows each.
    assert report["offline"]["val"]["一"]["windows"] == T - 1
    assert report["offline"]["val"]["all"]["windows"] == 2 * (T - 1)
    md = (straight.run_dir / "REPORT.md").read_text()
    assert "| 一 |" in md and "| 人 |" in md and "translation RMSE [mm]" in md


def test_resume_is_bit_identical(demos_dir, dataset, straight, tmp_path):
    cfg = tiny_config(demos_dir)
    first = train_run.run(cfg, tmp_path / "r", stop_at=3, progress=False, dataset=dataset)
    assert first.step == 3 and first.report is None
    resumed = train_run.run(cfg, resume=tmp_path / "r", progress=False, dataset=dataset)
    assert resumed.step == 6
    a = jax.tree.leaves(jax.device_get(straight.state.params))
    b = jax.tree.leaves(jax.device_get(resumed.state.params))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    opt_a = jax.tree.leaves(jax.device_get(straight.state.opt_state))
    opt_b = jax.tree.leaves(jax.device_get(resumed.state.opt_state))
    for x, y in zip(opt_a, opt_b, strict=True):
        np.testing.assert_array_equal(x, y)

    def train_losses(run_dir):
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        return [(r["step"], r["loss"]) for r in map(json.loads, lines) if r["split"] == "train"]

    assert train_losses(tmp_path / "r") == train_losses(straight.run_dir)


def test_resume_with_another_model_is_refused(demos_dir, dataset, straight):
    cfg = tiny_config(demos_dir, a="model.latent_dim=6", b="model.window=2")
    with pytest.raises(
        CheckpointError, match=r"model\.latent_dim=4 \(expected 6\).*model\.window=3"
    ):
        train_run.run(cfg, resume=straight.run_dir, progress=False, dataset=dataset)


def test_existing_run_folder_is_refused(demos_dir, dataset, tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"not empty: pass --overwrite.*--resume"):
        train_run.run(tiny_config(demos_dir), tmp_path / "r", progress=False, dataset=dataset)
    assert (tmp_path / "r" / "notes.txt").read_text() == "mine"


def test_cli_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(train_run.main, ["--config", "nope"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: unknown config 'nope'") and err.count("\n") == 1
    with pytest.raises(ConfigError, match="drop --config"):
        train_run.main(["--resume", "runs/x", "--config", "full"])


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


def test_loss_curves_png(tmp_path):
    records = [{"step": s, "split": "train", "loss": 1.0 / s, "kl": 0.1} for s in range(1, 20)]
    records.append(
        {"step": 10, "split": "val", "loss": 0.2, "trans_rmse_mm": 3.0, "rot_err_deg": 1.0}
    )
    path = plots.loss_curves(records, tmp_path / "c.png", title="t")
    img = cv2.imread(str(path))
    assert img.shape == (400, 1120, 3)


def test_plot_puts_larger_values_higher_on_a_log_axis():
    x = np.arange(10.0)
    red, blue = (255, 0, 0), (0, 0, 255)
    panel = plots.Panel(
        "t",
        (
            plots.Series("one", x, np.ones(10), color=red),
            plots.Series("hundred", x, np.full(10, 100.0), color=blue),
            plots.Series("gaps", x, np.array([1, np.nan, 0, -1, 5, 5, 5, np.inf, 5, 5.0])),
        ),
    )
    img = plots.render([panel], panel_size=(300, 200))
    assert img.shape == (200, 300, 3)

    def rows_of(color):
        hit = np.all(img[:, :150] == color, axis=-1)  # left part: clear of the legend
        return np.flatnonzero(hit.any(axis=1))

    r_one, r_hundred = rows_of(red), rows_of(blue)
    assert r_one.size and r_hundred.size
    # Top margin 36 px, bottom 46: the plot spans rows 36..154; 1 and 100 are its ends, padded
    # by 5 % of the (log) range, so 100 sits near row 36 + 0.05/1.1 * 118 and 1 near 154 - that.
    assert abs(r_hundred.mean() - (36 + 118 * 0.05 / 1.1)) < 3
    assert abs(r_one.mean() - (154 - 118 * 0.05 / 1.1)) < 3


def test_nice_ticks():
    np.testing.assert_allclose(plots.nice_ticks(0, 2800), [0, 500, 1000, 1500, 2000, 2500])
    np.testing.assert_allclose(plots.nice_ticks(0.13, 0.61, 5), [0.2, 0.3, 0.4, 0.5, 0.6])


def test_cli_trains_from_a_config_file_and_refuses_a_finished_resume(
    demos_dir, straight, tmp_path, capsys
):
    # The tiny config as a config file (same step config as `straight`: no new compile).
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(config_to_dict(tiny_config(demos_dir))))
    out = tmp_path / "cli_run"
    assert train_run.main(["--config", str(path), "--out", str(out), "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    assert f"run folder: {out}" in stdout and "val: translation RMSE" in stdout
    assert (out / "report.json").is_file()
    with pytest.raises(ConfigError, match=r"at step 6 >= steps=6: pass --steps N with N > 6"):
        train_run.main(["--resume", str(out), "--no-progress"])
