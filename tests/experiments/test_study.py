"""experiments/study.py: the paired bootstrap and the pooled Wilson interval on hand-made
outcomes, and a job's resume (training and evaluation stubbed)."""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import study
from study_helpers import fake_report

from calligrax.errors import ConfigError
from calligrax.task import metrics
from calligrax.train import checkpoint, rounds
from calligrax.train.config import config_to_dict


def test_paired_difference_of_identical_outcomes_is_zero():
    base = [np.array([1, 0, 1, 1.0]), np.array([0, 0, 1, 1.0]), np.array([1, 1, 1, 0.0])]
    assert study.paired_difference(base, [b.copy() for b in base]) == (0.0, 0.0, 0.0)


def test_paired_difference_of_a_known_difference():
    ones = [np.ones(100)] * 3
    assert study.paired_difference(ones, [np.zeros(100)] * 3) == (-1.0, -1.0, -1.0)
    # Half of every seed's episodes lost: Δ = -0.5; the episodes' spread only (the seeds
    # agree), sd 0.5 / sqrt(300) ≈ 0.029, so the interval is about -0.5 ± 0.057.
    half = [np.r_[np.zeros(50), np.ones(50)]] * 3
    d, lo, hi = study.paired_difference(ones, half)
    assert d == -0.5 and -0.57 < lo < -0.53 and -0.47 < hi < -0.43


def test_paired_difference_resamples_the_training_seeds():
    # One seed of three loses every episode, the others none: Δ = -1/3, but which seeds a
    # draw holds decides it: 0 of the lost seed in 3 draws (p 8/27) gives 0, 3 (p 1/27) -1.
    ones = [np.ones(20)] * 3
    other = [np.zeros(20), np.ones(20), np.ones(20)]
    d, lo, hi = study.paired_difference(ones, other)
    assert d == pytest.approx(-1 / 3) and lo == -1.0 and hi == 0.0
    with pytest.raises(ConfigError, match="pair 1 has 20 and 19 episodes"):
        study.paired_difference(ones, [np.ones(20), np.ones(19), np.ones(20)])


def test_pooled_and_outcomes_of_reports():
    a = fake_report("一人", [1, 1, 0, 1], [0, 0, 0, 1])
    b = fake_report("一人", [1, 1, 1, 1], [1, 0, 0, 0])
    np.testing.assert_array_equal(study.outcomes(a, "perturbed"), [0, 0, 0, 1])
    np.testing.assert_array_equal(study.outcomes(a, "nominal", "人"), [0, 1])
    got = study.pooled([a, b], "nominal")
    assert got == {"per_seed": [3, 4], "n_per_seed": [4, 4],
                   "ci95": list(metrics.wilson_interval(7, 8))}  # fmt: skip
    assert study.pooled([a, b], "perturbed", "一")["per_seed"] == [0, 1]


@pytest.fixture
def stubbed(monkeypatch):
    """Training and evaluation replaced by stubs that write what the real ones would (a
    checkpoint's meta, config.json, report.json) and count their calls."""
    calls = {"train": 0, "eval": 0}

    def train(cfg, run_dir, progress=True):
        ckpt = run_dir / "ckpt_00000006"
        trained = not (ckpt / checkpoint.META_FILE).is_file()
        ckpt.mkdir(parents=True, exist_ok=True)
        (ckpt / checkpoint.META_FILE).write_text("{}")
        (run_dir / "config.json").write_text(json.dumps(config_to_dict(cfg)))
        calls["train"] += trained
        return trained

    def evaluate(run_dir, cfg, characters, out, progress=True):
        calls["eval"] += 1
        report = fake_report("一", [1] * cfg.seeds, [0] * cfg.seeds,
                             path=str(run_dir / "ckpt_00000006"))  # fmt: skip
        out.mkdir(parents=True)
        (out / "report.json").write_text(json.dumps(report))
        return types.SimpleNamespace(report=report)

    monkeypatch.setattr(rounds, "train_or_resume", train)
    monkeypatch.setattr(study.eval_run, "evaluate_checkpoint", evaluate)
    return calls


def test_a_job_trained_and_evaluated_is_not_redone(stubbed, tmp_path):
    job = study.Job(("plain", "ablation_no_vae"), ("name=x",), 1, tmp_path / "run")
    assert study.finished(job, 2) is None
    report = study.train_and_eval(job, 2)
    assert stubbed == {"train": 1, "eval": 1} and report["seeds"] == [0, 1]
    where = study.where(job.run_dir)
    assert len(where["train"]) == 1 and where["eval"]["devices"] >= 1
    assert {"host", "device", "wall_s", "finished"} <= where["eval"].keys()
    assert study.train_and_eval(job, 2) == report and stubbed == {"train": 1, "eval": 1}
    assert study.finished(job, 2) == report
    # More evaluation seeds: the evaluation again, not the training.
    assert study.train_and_eval(job, 3)["seeds"] == [0, 1, 2]
    assert stubbed == {"train": 1, "eval": 2} and len(study.where(job.run_dir)["train"]) == 1
    # The run chose another checkpoint: its evaluation is of another policy.
    (job.run_dir / "ckpt_00000009").mkdir()
    (job.run_dir / "ckpt_00000009" / checkpoint.META_FILE).write_text("{}")
    assert study.finished(job, 3) is None
    # Its checkpoints moved away (a job run elsewhere, its results brought back): the
    # evaluation stands; without where.json (nothing the study ran) it does not.
    assert study.train_and_eval(job, 3)["seeds"] == [0, 1, 2] and stubbed["eval"] == 3
    for ckpt in checkpoint.list_checkpoints(job.run_dir):
        shutil.rmtree(ckpt)
    assert study.finished(job, 3)["seeds"] == [0, 1, 2] and study.finished(job, 2) is None
    (job.run_dir / study.WHERE).unlink()
    assert study.finished(job, 3) is None
    # Another config in the same folder is refused, not resumed.
    other = study.Job(("plain",), ("name=x",), 1, job.run_dir)
    with pytest.raises(
        ConfigError,
        match=r"another config \(its loss.kl 0.0, not 0.001; model.variational False, not True\)",
    ):
        study.finished(other, 3)


def test_run_jobs_runs_only_what_is_not_done(stubbed, tmp_path, monkeypatch):
    done = study.Job(("plain",), ("name=a",), 0, tmp_path / "plain" / "seed0")
    todo = study.Job(("plain",), ("name=b",), 1, tmp_path / "plain" / "seed1")
    study.train_and_eval(done, 2)
    ran = []

    def processes(tasks, parallel):
        ran.extend(tasks)
        study.train_and_eval(todo, 2)  # what the job's process does
        return []

    monkeypatch.setattr(study, "run_processes", processes)
    reports = study.run_jobs([done, todo], 2, 3, tmp_path)
    assert [log for _, log in ran] == [tmp_path / "logs" / "plain_seed1.log"]
    cmd = ran[0][0]
    assert cmd[2:] == [str(todo.run_dir), "--config", "plain", "--seed", "1", "--seeds", "2",
                       "name=b"]  # fmt: skip
    assert set(reports) == {done, todo} and reports[todo]["seeds"] == [0, 1]


def test_a_jobs_command_line_is_the_job(monkeypatch):
    job = study.Job(("plain", "ablation_resnet"), ("name=b", "steps=9"), 2, Path("runs/x"))
    got = []
    monkeypatch.setattr(study, "train_and_eval", lambda *a: got.append(a))
    monkeypatch.setattr(sys, "argv", job.command(5)[1:])
    assert study.main() == 0 and got == [(job, 5)]


def test_run_processes_logs_each_and_names_the_failed(tmp_path):
    ok, bad = tmp_path / "logs" / "ok.log", tmp_path / "logs" / "bad.log"
    tasks = [([sys.executable, "-c", "print('written')"], ok),
             ([sys.executable, "-c", "import sys; sys.exit(3)"], bad)]  # fmt: skip
    assert study.run_processes(tasks, 2) == [bad]
    assert "written" in ok.read_text() and Path(bad).is_file()
