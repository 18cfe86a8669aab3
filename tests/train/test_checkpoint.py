"""Checkpoints: exact round trip, newest-checkpoint resolution, atomic replacement, and clear
refusals of missing, corrupt or mismatched checkpoints (no training: fresh states only)."""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import WHOLE_GLYPH, WHOLE_GLYPH_RULES

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.errors import CheckpointError
from calligrax.policy import model, normalize
from calligrax.policy.config import ModelConfig
from calligrax.train import checkpoint, optim
from calligrax.train import step as train_step
from calligrax.train.config import DaggerConfig, TrainConfig


def tiny_config(**model_overrides) -> TrainConfig:
    m = dict(
        image_size=16, channels=(4, 8), fpn_channels=4, glyph_size=16, glyph_channels=(4,),
        glyph_dim=4, encoder_hidden=8, latent_dim=4, lstm_hidden=8, decoder_hidden=8, window=3, **WHOLE_GLYPH,
    )  # fmt: skip
    m.update(model_overrides)
    return TrainConfig(
        model=ModelConfig(**m),
        steps=10,
        dagger=DaggerConfig(rounds=0),
        rules=WHOLE_GLYPH_RULES,
        name="tiny",
    )


NORM = normalize.Normalization(
    pose_mean_3=jnp.array([0.42, 0.0, 0.01], jnp.float32),
    pose_std_3=jnp.array([0.02, 0.03, 0.004], jnp.float32),
)


@functools.cache
def state_with_data(cfg):
    """A state of the config's shapes filled with random numbers (random optimizer moments
    too): built from shapes alone, so nothing compiles."""
    rng = np.random.default_rng(0)

    def fill(spec):
        if np.issubdtype(spec.dtype, np.integer):
            return jnp.asarray(rng.integers(0, 100, spec.shape), spec.dtype)
        return jnp.asarray(rng.standard_normal(spec.shape), spec.dtype)

    params_spec = jax.eval_shape(
        functools.partial(model.init_policy, cfg=cfg.model), jax.random.key(0)
    )
    layout = optim.ParamLayout.of(params_spec)
    optimizer = optim.make_optimizer(cfg.optim, cfg.steps, layout)
    opt_spec = jax.eval_shape(optimizer.init, jax.ShapeDtypeStruct((layout.size,), jnp.float32))
    return train_step.TrainState(
        jax.tree.map(fill, params_spec), jax.tree.map(fill, opt_spec), jnp.zeros((), jnp.int32)
    )


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype


@pytest.fixture
def saved(tmp_path):
    cfg = tiny_config()
    state = state_with_data(cfg)
    key = jax.random.fold_in(jax.random.key(9), 1)
    path = checkpoint.save_checkpoint(tmp_path, 7, state.params, state.opt_state, key, cfg, NORM)
    return cfg, state, key, path


def test_round_trip_is_exact(saved, tmp_path):
    cfg, state, key, path = saved
    assert path == tmp_path / "ckpt_00000007"
    ckpt = checkpoint.load_checkpoint(tmp_path, expect_config=cfg)
    assert ckpt.step == 7 and ckpt.config == cfg and ckpt.path == path
    leaves_equal(ckpt.params, state.params)
    leaves_equal(ckpt.opt_state, state.opt_state)
    assert jax.tree.structure(ckpt.opt_state) == jax.tree.structure(state.opt_state)
    np.testing.assert_array_equal(jax.random.key_data(ckpt.key), jax.random.key_data(key))
    # The restored key draws the same numbers.
    np.testing.assert_array_equal(jax.random.normal(ckpt.key, (3,)), jax.random.normal(key, (3,)))
    np.testing.assert_array_equal(ckpt.norm.pose_std_3, NORM.pose_std_3)
    names = np.load(path / "arrays.npz").files
    assert "params['latent_head']['w']" in names and "key" in names


def test_latest_resolution_and_pruning(saved, tmp_path):
    cfg, state, key, _ = saved
    for step in (12, 3):
        checkpoint.save_checkpoint(tmp_path, step, state.params, state.opt_state, key, cfg, NORM)
    (tmp_path / "ckpt_00000099").mkdir()  # incomplete (no meta.json): not a checkpoint
    (tmp_path / ".ckpt_00000100.tmpdir").mkdir()  # a crashed write
    steps = [p.name for p in checkpoint.list_checkpoints(tmp_path)]
    assert steps == ["ckpt_00000003", "ckpt_00000007", "ckpt_00000012"]
    assert checkpoint.resolve(tmp_path) == tmp_path / "ckpt_00000012"
    assert checkpoint.resolve(tmp_path / "latest") == tmp_path / "ckpt_00000012"
    assert checkpoint.load_checkpoint(tmp_path / "ckpt_00000003").step == 3
    checkpoint.prune_checkpoints(tmp_path, keep=1, protect=(3,))  # a DAgger round's start
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == [
        "ckpt_00000003",
        "ckpt_00000012",
    ]
    checkpoint.prune_checkpoints(tmp_path, keep=1)
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == ["ckpt_00000012"]


def test_a_runs_chosen_checkpoint_is_its_policy_and_best(tmp_path):
    for step in (6, 9):
        (tmp_path / f"ckpt_0000000{step}").mkdir()
        (tmp_path / f"ckpt_0000000{step}" / checkpoint.META_FILE).write_text("{}")
    assert checkpoint.resolve_policy(tmp_path) == tmp_path / "ckpt_00000009"  # none chosen
    with pytest.raises(CheckpointError, match=r"chose no checkpoint \(no best.json"):
        checkpoint.resolve(tmp_path / "best")
    (tmp_path / checkpoint.BEST_FILE).write_text(json.dumps({"step": 6}))
    assert checkpoint.resolve_policy(tmp_path) == tmp_path / "ckpt_00000006"
    assert checkpoint.resolve(tmp_path / "best") == tmp_path / "ckpt_00000006"
    assert checkpoint.resolve(tmp_path) == tmp_path / "ckpt_00000009"  # resuming: the newest
    named = tmp_path / "ckpt_00000009"
    assert checkpoint.resolve_policy(named) == named  # a checkpoint named is that one
    (tmp_path / checkpoint.BEST_FILE).write_text(json.dumps({"step": 3}))
    with pytest.raises(CheckpointError, match=r"chooses ckpt_00000003, which is missing"):
        checkpoint.resolve_policy(tmp_path)
    (tmp_path / checkpoint.BEST_FILE).write_text("{}")
    with pytest.raises(CheckpointError, match=r"best.json is unreadable"):
        checkpoint.resolve_policy(tmp_path)


def test_saving_the_same_step_replaces_it(saved, tmp_path):
    cfg, state, key, path = saved
    params = jax.tree.map(lambda x: np.asarray(x) + 1, state.params)
    checkpoint.save_checkpoint(tmp_path, 7, params, state.opt_state, key, cfg, NORM)
    leaves_equal(checkpoint.load_checkpoint(path).params, params)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt_00000007"]  # no leftovers


def test_mismatched_model_is_refused_naming_the_fields(saved, tmp_path):
    other = tiny_config(latent_dim=6, bidirectional=False)
    with pytest.raises(
        CheckpointError,
        match=r"different model: model\.latent_dim=4 \(expected 6\); model\.bidirectional=True "
        r"\(expected False\)",
    ):
        checkpoint.load_checkpoint(tmp_path, expect_config=other)
    # A ModelConfig works as the expectation too; other sections may differ (e.g. steps).
    with pytest.raises(CheckpointError, match=r"model\.latent_dim"):
        checkpoint.load_checkpoint(tmp_path, expect_config=other.model)
    more_steps = dataclasses.replace(tiny_config(), steps=99)
    assert checkpoint.load_checkpoint(tmp_path, expect_config=more_steps).step == 7


def test_wrong_array_shapes_are_refused(tmp_path):
    cfg = tiny_config()
    state = state_with_data(cfg)
    params = jax.tree.map(lambda x: x, state.params)
    params["latent_head"]["w"] = jnp.zeros((3, 3))
    checkpoint.save_checkpoint(tmp_path, 1, params, state.opt_state, jax.random.key(0), cfg, NORM)
    with pytest.raises(CheckpointError, match=r"params\['latent_head'\]\['w'\] is float32\[3, 3\]"):
        checkpoint.load_checkpoint(tmp_path)


def test_missing_arrays_are_refused(tmp_path):
    cfg = tiny_config()
    state = state_with_data(cfg)
    params = dict(state.params)
    del params["latent_head"]
    checkpoint.save_checkpoint(tmp_path, 1, params, state.opt_state, jax.random.key(0), cfg, NORM)
    with pytest.raises(CheckpointError, match=r"missing arrays \[\"params\['latent_head'\]"):
        checkpoint.load_checkpoint(tmp_path)


def test_a_changed_digit_of_the_metadata_is_refused(saved):
    _, _, _, path = saved
    meta = json.loads((path / "meta.json").read_text())
    meta["normalization"]["pose_mean_3"][0] += 0.1  # the pen 10 cm elsewhere
    (path / "meta.json").write_text(json.dumps(meta, indent=1))
    with pytest.raises(CheckpointError, match=r"meta.json does not match its own checksum"):
        checkpoint.load_checkpoint(path)
    del meta["meta_sha256"]  # a checkpoint written before the checksum: nothing to check
    (path / "meta.json").write_text(json.dumps(meta, indent=1))
    assert checkpoint.load_checkpoint(path).norm.pose_mean_3[0] == pytest.approx(
        meta["normalization"]["pose_mean_3"][0]
    )


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("step", "20", r"step is '20', expected an integer >= 0"),
        ("step", None, r"step is None, expected an integer >= 0"),
        ("arrays_sha256", 7, r"arrays_sha256 is 7, expected 64 hex digits"),
        ("config", [], r"config is \[\], expected a JSON object"),
        ("key_impl", None, r"key_impl is None, expected a string"),
        ("log_window", {"sums": {}, "count": "x"}, r"log_window is .*, expected"),
        ("log_window", 3, r"log_window is 3, expected"),
        ("normalization", "0.5", r"normalization is '0.5', expected a JSON object"),
    ],
)
def test_a_malformed_metadata_field_is_refused_by_name(saved, field, value, message):
    _, _, _, path = saved
    meta = json.loads((path / "meta.json").read_text())
    del meta["meta_sha256"]  # no checksum to catch it first (as before checksums existed)
    meta[field] = value
    (path / "meta.json").write_text(json.dumps(meta, indent=1))
    with pytest.raises(CheckpointError, match=r"meta.json: " + message):
        checkpoint.load_checkpoint(path)
    (path / "meta.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"meta.json holds no JSON object"):
        checkpoint.load_checkpoint(path)


def test_corrupt_or_missing_files_are_refused(saved, tmp_path):
    _, _, _, path = saved
    data = bytearray((path / "arrays.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (path / "arrays.npz").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match the checksum"):
        checkpoint.load_checkpoint(path)
    (path / "arrays.npz").unlink()
    with pytest.raises(CheckpointError, match="lacks arrays.npz"):
        checkpoint.load_checkpoint(path)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not JSON"):
        checkpoint.load_checkpoint(path)
    (path / "meta.json").write_text(json.dumps({"format": 1}))
    with pytest.raises(CheckpointError, match="lacks step"):
        checkpoint.load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        checkpoint.load_checkpoint(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="holds no complete checkpoint"):
        checkpoint.load_checkpoint(empty)


def test_a_checkpoint_from_before_the_sprung_pen_is_refused_in_one_line(saved):
    _, _, _, path = saved
    meta_path = path / checkpoint.META_FILE
    meta = json.loads(meta_path.read_text())
    del meta["normalization"]["press_compression"]
    meta["meta_sha256"] = checkpoint._meta_sha256(meta)  # as such a checkpoint was written
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="before the pen had its sprung holder.*make train"):
        checkpoint.load_checkpoint(path)
