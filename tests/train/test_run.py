"""Training: config, data windows, the jitted step (compiles once), NaN guard, exact resume,
run folders, the offline report and the loss-curve PNG, on a tiny model and tiny fake data."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import cv2
import jax
import numpy as np
import pytest
from tiny_train import CHARS, T, tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli, io
from calligrax.errors import CalligraxError, CheckpointError, ConfigError
from calligrax.train import __main__ as train_cli
from calligrax.train import checkpoint, rounds
from calligrax.train import run as train_run
from calligrax.train.config import (
    config_to_dict,
)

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
        cli.run_main(train_cli.main, ["--config", "nope"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: unknown config 'nope'") and err.count("\n") == 1
    with pytest.raises(ConfigError, match="drop --config"):
        train_cli.main(["--resume", "runs/x", "--config", "full"])


def test_cli_trains_from_a_config_file_and_refuses_a_finished_resume(
    demos_dir, straight, tmp_path, capsys
):
    # The tiny config as a config file (same step config as `straight`: no new compile).
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(config_to_dict(tiny_config(demos_dir))))
    out = tmp_path / "cli_run"
    assert train_cli.main(["--config", str(path), "--out", str(out), "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    assert f"run folder: {out}" in stdout and "val: translation RMSE" in stdout
    assert (out / "report.json").is_file()
    with pytest.raises(ConfigError, match=r"at step 6 >= steps=6: pass --steps N with N > 6"):
        train_cli.main(["--resume", str(out), "--no-progress"])


def _records(run_dir):
    """metrics.jsonl without its wall-time field."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k != "steps_per_s"} for line in lines]


@pytest.fixture(scope="module")
def logged_every_2(demos_dir, dataset, tmp_path_factory):
    """Six steps straight through, logging every 2 steps and checkpointing every 3."""
    cfg = tiny_config(demos_dir, log="log_every=2")
    run_dir = tmp_path_factory.mktemp("runs") / "every2"
    train_run.run(cfg, run_dir, progress=False, dataset=dataset)
    return cfg, run_dir


def test_resume_logs_what_the_uninterrupted_run_logs(dataset, logged_every_2, tmp_path):
    cfg, straight_dir = logged_every_2
    # The checkpoint at step 3 falls inside the log window of steps 3-4.
    train_run.run(cfg, tmp_path / "r", stop_at=3, progress=False, dataset=dataset)
    train_run.run(cfg, resume=tmp_path / "r", progress=False, dataset=dataset)
    assert _records(tmp_path / "r") == _records(straight_dir)


def test_a_torn_last_metrics_line_is_dropped_and_any_other_refused(
    dataset, logged_every_2, tmp_path, capsys
):
    cfg, straight_dir = logged_every_2
    run_dir = tmp_path / "r"
    train_run.run(cfg, run_dir, stop_at=3, progress=False, dataset=dataset)
    metrics = run_dir / "metrics.jsonl"
    good = metrics.read_text()
    config = (run_dir / "config.json").read_text()
    metrics.write_text(good + '{"step": 61, "split": "tra')  # killed mid-write
    train_run.run(cfg, resume=run_dir, stop_at=4, progress=False, dataset=dataset)
    assert "dropping its torn last line" in capsys.readouterr().err
    good = metrics.read_text()
    config = (run_dir / "config.json").read_text()
    metrics.write_text('{"step": 1, "spl\n' + good)
    with pytest.raises(ConfigError, match=r"metrics.jsonl line 1 is not a metrics record"):
        train_run.run(cfg, resume=run_dir, progress=False, dataset=dataset)
    assert (run_dir / "config.json").read_text() == config  # refused before any rewrite
    metrics.write_text(good)
    train_run.run(cfg, resume=run_dir, progress=False, dataset=dataset)
    assert _records(run_dir) == _records(straight_dir)


def test_partial_checkpoints_are_removed_on_the_next_start(demos_dir, dataset, tmp_path):
    cfg = tiny_config(demos_dir)
    train_run.run(cfg, tmp_path / "r", stop_at=3, progress=False, dataset=dataset)
    partial = tmp_path / "r" / ".ckpt_00000004.k1ll3d"
    partial.mkdir()
    (partial / "arrays.npz").write_bytes(b"half")
    train_run.run(cfg, resume=tmp_path / "r", stop_at=4, progress=False, dataset=dataset)
    assert not partial.exists()


def test_overwrite_replaces_a_run_only_after_the_inputs_are_checked(demos_dir, straight, tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "notes.txt").write_text("mine")
    bad = tiny_config(demos_dir, d=f"data.demos={tmp_path / 'nothing'}", c="data.characters=Ω")
    for folder in (victim, straight.run_dir):
        before = sorted(p.name for p in folder.iterdir())
        with pytest.raises(CalligraxError):
            train_run.run(bad, folder, overwrite=True, progress=False)
        assert sorted(p.name for p in folder.iterdir()) == before
    with pytest.raises(ConfigError, match="is not a calligrax run folder"):
        train_run.run(tiny_config(demos_dir), victim, overwrite=True, progress=False)
    assert (victim / "notes.txt").read_text() == "mine"


def test_a_second_writer_is_refused(demos_dir, dataset, tmp_path):
    cfg = tiny_config(demos_dir)
    train_run.run(cfg, tmp_path / "r", stop_at=3, progress=False, dataset=dataset)
    with io.FolderLock(tmp_path / "r", "run folder"):  # as a run in progress holds it
        with pytest.raises(ConfigError, match=r"r is being written by process \d+"):
            train_run.run(cfg, resume=tmp_path / "r", progress=False, dataset=dataset)
        with pytest.raises(ConfigError, match=r"being written by process|not empty"):
            train_run.run(cfg, tmp_path / "r", overwrite=True, progress=False, dataset=dataset)
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path / "r")] == ["ckpt_00000003"]


def test_a_run_that_fails_before_its_first_step_leaves_the_folder_as_it_was(
    demos_dir, dataset, tmp_path, monkeypatch
):
    def broken(*args, **kwargs):
        raise RuntimeError("no device")

    monkeypatch.setattr(train_run, "TrainStep", broken)
    with pytest.raises(RuntimeError, match="no device"):
        train_run.run(tiny_config(demos_dir), tmp_path / "r", progress=False, dataset=dataset)
    assert not (tmp_path / "r").exists()
    (tmp_path / "mine").mkdir()  # a user's own empty folder, named with --out
    with pytest.raises(RuntimeError, match="no device"):
        train_run.run(tiny_config(demos_dir), tmp_path / "mine", progress=False, dataset=dataset)
    assert (tmp_path / "mine").is_dir() and not any((tmp_path / "mine").iterdir())


def test_train_or_resume_skips_a_finished_run_and_resumes_a_partial_one(
    demos_dir, straight, tmp_path
):
    cfg = tiny_config(demos_dir)
    assert not rounds.train_or_resume(cfg, straight.run_dir, progress=False)  # 6 of 6 done
    partial = tmp_path / "partial"
    train_run.run(cfg, partial, stop_at=3, progress=False)
    assert rounds.train_or_resume(cfg, partial, progress=False)
    assert checkpoint.load_checkpoint(partial).step == 6
    assert rounds.train_or_resume(cfg, tmp_path / "new", progress=False)
    assert checkpoint.load_checkpoint(tmp_path / "new").step == 6


# ------------------------------------------------------------- nothing lost: overwrite, resume


def _sums(folder):
    """{relative path: sha256} of every file under `folder`."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_a_failed_overwrite_puts_the_old_run_back_byte_for_byte(
    demos_dir, dataset, straight, tmp_path, monkeypatch
):
    old = tmp_path / "old"
    shutil.copytree(straight.run_dir, old)
    before = _sums(old)
    cfg = tiny_config(demos_dir)

    def broken(*args, **kwargs):
        raise OverflowError("before the first step")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # Ctrl-C after some steps, before the first checkpoint

    for module, name, fake, error in (
        (train_run, "TrainStep", broken, OverflowError),
        (checkpoint, "save_checkpoint", interrupted, KeyboardInterrupt),
    ):
        with monkeypatch.context() as patch:
            patch.setattr(module, name, fake)
            with pytest.raises(error):
                train_run.run(cfg, old, overwrite=True, progress=False, dataset=dataset)
        assert _sums(old) == before
        assert [p.name for p in tmp_path.iterdir()] == ["old"]  # nothing left aside

    seen = []  # the old run is still aside while the first checkpoint is written
    save = checkpoint.save_checkpoint

    def watched(*args, **kwargs):
        seen.append(sorted(p.name for p in tmp_path.iterdir()))
        return save(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "save_checkpoint", watched)
    train_run.run(cfg, old, overwrite=True, stop_at=3, progress=False, dataset=dataset)
    assert seen == [[f".old.old-{os.getpid()}", "old"]]
    assert [p.name for p in tmp_path.iterdir()] == ["old"]  # replaced once it had a checkpoint
    assert [p.name for p in checkpoint.list_checkpoints(old)] == ["ckpt_00000003"]


def test_resuming_an_older_checkpoint_is_refused_while_newer_ones_exist(
    dataset, logged_every_2, tmp_path, capsys
):
    cfg, straight_dir = logged_every_2
    run_dir = tmp_path / "r"
    shutil.copytree(straight_dir, run_dir)
    before = _sums(run_dir)
    with pytest.raises(ConfigError, match=r"holds ckpt_00000006, report.json \(step 6\), newer "
                       r"than ckpt_00000003: .*--resume .*ckpt_00000003 --out NEW"):  # fmt: skip
        train_run.run(cfg, resume=run_dir / "ckpt_00000003", stop_at=5, progress=False,
                      dataset=dataset)  # fmt: skip
    assert _sums(run_dir) == before
    # Continuing from it in a new folder leaves the run alone.
    train_run.run(cfg, tmp_path / "branch", resume=run_dir / "ckpt_00000003", stop_at=5,
                  progress=False, dataset=dataset)  # fmt: skip
    assert _sums(run_dir) == before
    assert checkpoint.load_checkpoint(tmp_path / "branch").step == 5


def test_a_run_stopped_before_its_report_resumes_to_write_it(
    dataset, logged_every_2, tmp_path, monkeypatch
):
    cfg, straight_dir = logged_every_2
    run_dir = tmp_path / "r"

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # after the last checkpoint, before the report

    with monkeypatch.context() as patch:
        patch.setattr(train_run, "offline_report", killed)
        with pytest.raises(KeyboardInterrupt):
            train_run.run(cfg, run_dir, progress=False, dataset=dataset)
    assert checkpoint.load_checkpoint(run_dir).step == 6 and not (run_dir / "report.json").exists()
    result = train_run.run(cfg, resume=run_dir, progress=False, dataset=dataset)
    want = json.loads((straight_dir / "report.json").read_text())["offline"]
    assert result.report["offline"] == want
    assert json.loads((run_dir / "report.json").read_text())["offline"] == want
    assert (run_dir / "REPORT.md").is_file() and _records(run_dir) == _records(straight_dir)
    with pytest.raises(ConfigError, match=r"at step 6 >= steps=6"):  # now it is finished
        train_run.run(cfg, resume=run_dir, progress=False, dataset=dataset)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda good: "", r"holds 0 records up to step 3, but 2 were written before ckpt_00000003"),
        (lambda good: good.splitlines(True)[0], r"holds 1 records up to step 3, but 2"),
        (lambda good: good.replace('"step": 2,', '"step": "2",', 1),
         r"line 1 has step '2': expected an integer >= 0"),
        (lambda good: good.replace('"step": 2,', '"step": null,', 1),
         r"line 1 has step None: expected an integer >= 0"),
        (lambda good: good.replace('"split": "train"', '"split": 3', 1),
         r"line 1 has split 3: expected train or val"),
        (lambda good: good.encode().replace(b'"train"', b'"tr\xff\xfein"', 1),
         r"line 1 is not UTF-8 text"),
    ],
)  # fmt: skip
def test_damaged_metrics_are_refused_by_name_and_line(
    dataset, logged_every_2, tmp_path, damage, message
):
    cfg, _ = logged_every_2
    run_dir = tmp_path / "r"
    train_run.run(cfg, run_dir, stop_at=3, progress=False, dataset=dataset)
    metrics = run_dir / "metrics.jsonl"
    damaged = damage(metrics.read_text())
    metrics.write_bytes(damaged if isinstance(damaged, bytes) else damaged.encode())
    before = _sums(run_dir)
    with pytest.raises(ConfigError, match=r"metrics.jsonl " + message):
        train_run.run(cfg, resume=run_dir, progress=False, dataset=dataset)
    assert _sums(run_dir) == before
