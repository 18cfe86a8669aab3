"""experiments/ablations/run.py: the variants' configs on both settings, the verdict rule, and
RESULTS.md written from hand-made reports (no training, no evaluation)."""

from __future__ import annotations

import json
import sys

import pytest
import study
from study_helpers import fake_report, load_script

from calligrax.train.config import config_to_dict, named_config, resolve_config

ablations = load_script("ablations/run.py", "ablations_run")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


@pytest.mark.parametrize("setting", ["plain", "default"])
def test_each_variant_is_its_setting_and_one_ablation(tmp_path, setting):
    base = _flat(config_to_dict(resolve_config([setting])))
    jobs = ablations.jobs(setting, [0, 2], tmp_path, ["log_every=5"])
    assert list(jobs)[:6] == [(v.name, 0) for v in ablations.VARIANTS]
    for (name, seed), job in jobs.items():
        assert job.run_dir == tmp_path / setting / name / f"seed{seed}"
        cfg = _flat(config_to_dict(job.config()))
        changed = {k: v for k, v in cfg.items() if v != base[k]}
        variant = next(v for v in ablations.VARIANTS if v.name == name)
        ablation = _flat(named_config(variant.config)) if variant.config else {}
        expect = {**ablation, "log_every": 5, "name": f"{setting}-{name}-seed{seed}", "seed": seed}
        expect = {k: v for k, v in expect.items() if v != base[k]}
        assert changed == expect, (setting, name)
        assert (cfg["dagger.rounds"] == 0) == (setting == "plain")  # default: DAgger rounds


def test_the_verdict_rule():
    assert ablations.verdict(-0.2, -0.01) == "reproduced"
    assert ablations.verdict(0.0, 0.0) == "refuted"  # identical: the component does not help
    assert ablations.verdict(0.01, 0.2) == "refuted"
    for lo, hi in ((-0.1, 0.1), (-0.1, 0.0)):
        assert ablations.verdict(lo, hi) == "undecided at this sample size"


def _reports(chars="一人", n=4):
    """Two training seeds of one setting: the model completes everything; uni_lstm as the
    model; no_pose_aug nothing; the others lose one nominal episode of a seed."""
    everything, nothing = [1] * (len(chars) * n), [0] * (len(chars) * n)
    one_less = [0] + everything[1:]
    rows = {"model": (everything, everything), "uni_lstm": (everything, everything),
            "no_pose_aug": (nothing, nothing)}  # fmt: skip
    return {
        v.name: [fake_report(chars, *rows.get(v.name, (one_less if s == 0 else everything,
                                                       everything))) for s in (0, 1)]
        for v in ablations.VARIANTS
    }  # fmt: skip


def test_results_markdown_from_fake_reports():
    where = {"train": [{"host": "h1", "device": "NVIDIA H100", "devices": 1, "wall_s": 60.0},
                       {"host": "h1", "device": "NVIDIA H100", "devices": 1, "wall_s": 30.0}],
             "eval": {"host": "h1", "device": "NVIDIA H100", "devices": 1, "wall_s": 120.0}}  # fmt: skip
    wheres = {"plain": {v.name: [where, {}] for v in ablations.VARIANTS}}
    text, numbers = ablations.results_markdown(
        {"plain": _reports()}, wheres, {"plain": [0, 1]}, 4, ["steps=8"], 600.0
    )
    assert "(`eval --seeds 4 --no-video`) on characters 一人" in text and "`steps=8`" in text
    assert ablations.VERDICT_RULE in text
    model = "| The model (FPN encoder, VAE, BiLSTM, both augmentations) |"
    assert f"{model} 16/16 1.00 [0.81, 1.00] | 1.00 / 1.00 |  | 16/16 1.00 [0.81, 1.00] |" in text
    assert (
        "| W/O pose augmentation | 0/16 0.00 [0.00, 0.19] | 0.00 / 0.00 | -1.000 [-1.000, -1.000] "
        in text
    )
    # One nominal episode of 16 lost, all in seed 0: Δ = -1/16; resampling the two seeds
    # draws seed 1 alone a quarter of the time, so the interval reaches 0.
    nominal = numbers["plain"]["resnet"]["nominal"]
    assert nominal["per_seed"] == [7, 8] and nominal["difference"][0] == -1 / 16
    assert nominal["difference"][2] == 0.0 and nominal["verdict"].startswith("undecided")
    lines = text.splitlines()
    claims = [line for line in lines if line.startswith("- Removing")]
    assert len(claims) == 5
    assert claims[0] == ("- Removing the bidirectional LSTM lowers completion: nominal refuted "
                         "(Δ +0.000 [+0.000, +0.000]); perturbed refuted (Δ +0.000 [+0.000, +0.000]).")  # fmt: skip
    assert claims[4].startswith(
        "- Removing pose augmentation lowers completion: nominal reproduced"
    )
    assert "| 一人 " not in text and "| variant | 一 | 人 |" in text
    assert f"{model} 1.00 / 1.00 | 1.00 / 1.00 |" in text
    assert "| plain | model | 0 | h1 | 1 × NVIDIA H100 | 1.5 | 2.0 |" in text
    assert "| plain | model | 1 | — | — | — | — |" in text
    assert "add up to 21 min; this invocation of the study took 10 min" in text  # 6 x 3.5 min
    assert "Training seeds 0, 1." in text and "## Not finished" not in text


def _write_figures(job, data: bytes) -> None:
    """The two figures of `job`'s evaluation, each holding `data`."""
    figs = job.run_dir / "eval" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    for fig in ("canvases", "xy"):
        (figs / f"{fig}.png").write_bytes(data)


def test_results_keep_the_reading(tmp_path):
    path = tmp_path / "RESULTS.md"
    ablations.write_results(path, "# new tables\n")
    assert path.read_text() == "# new tables\n" + ablations.READING_MARK + "\n"
    path.write_text("# old tables\n" + ablations.READING_MARK + "\nmy reading\n")
    ablations.write_results(path, "# new tables\n")
    assert path.read_text() == "# new tables\n" + ablations.READING_MARK + "\nmy reading\n"


def test_main_writes_results_figures_and_numbers(tmp_path, monkeypatch):
    runs, results = tmp_path / "runs", tmp_path / "doc" / "RESULTS.md"
    reports = _reports()

    def run_jobs(jobs, eval_seeds, parallel, root):
        assert (eval_seeds, parallel, root) == (4, 6, runs) and len(jobs) == 6 * 2
        out = {}
        for job in jobs:
            _write_figures(job, f"{job.run_dir.parent.name} {job.seed}".encode())
            out[job] = reports[job.run_dir.parent.name][job.seed - 1]
        return out

    monkeypatch.setattr(study, "run_jobs", run_jobs)
    monkeypatch.setattr(sys, "argv", ["run.py", "--settings", "plain", "--seeds-train", "1", "2",
                                      "--seeds", "4", "--jobs", "6", "--runs", str(runs),
                                      "--results", str(results)])  # fmt: skip
    assert ablations.main() == 0
    assert (results.parent / "figures" / "plain" / "no_vae_xy.png").read_bytes() == b"no_vae 1"
    numbers = json.loads((runs / "ablations.json").read_text())
    assert numbers["seeds_train"] == {"plain": [1, 2]} and numbers["unfinished"] == []
    assert numbers["where"]["plain"]["model"] == [{}, {}]
    assert numbers["numbers"]["plain"]["no_pose_aug"]["perturbed"]["verdict"] == "reproduced"
    assert "## `plain`: behaviour cloning alone" in results.read_text()


def test_report_writes_the_finished_seeds_and_lists_the_rest(tmp_path, monkeypatch, capsys):
    """--report trains nothing: plain over its seeds whose six variants are all finished,
    default left out (only its model finished), and the unfinished jobs listed."""
    runs, results = tmp_path / "runs", tmp_path / "RESULTS.md"
    reports = _reports()

    def finished(job, eval_seeds):
        assert eval_seeds == 4
        setting, name = job.run_dir.parent.parent.name, job.run_dir.parent.name
        if setting == "default" and name != "model" or (job.seed == 2 and name == "no_vae"):
            return None
        _write_figures(job, b"png")
        return reports[name][job.seed % 2]

    def no_training(*args):
        raise AssertionError("--report must not run jobs")

    monkeypatch.setattr(study, "finished", finished)
    monkeypatch.setattr(study, "run_jobs", no_training)
    argv = ["run.py", "--settings", "plain", "default", "--seeds-train", "0", "1", "2",
            "--seeds", "4", "--runs", str(runs), "--results", str(results), "--report"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert ablations.main() == 0
    text = results.read_text()
    assert "## `plain`" in text and "Training seeds 0, 1." in text and "## `default`" not in text
    unfinished = [line for line in text.splitlines() if line.startswith("- `")]
    rest = "uni_lstm, no_vae, resnet, no_image_aug, no_pose_aug"
    assert unfinished == ["- `plain`, training seed 2: no_vae",
                          *(f"- `default`, training seed {s}: {rest}" for s in (0, 1, 2))]  # fmt: skip
    numbers = json.loads((runs / "ablations.json").read_text())
    assert (
        numbers["seeds_train"] == {"plain": [0, 1]}
        and numbers["unfinished"][0] == "plain/no_vae/seed2"
    )

    # Nothing finished for any seed: a one-line error, nothing written.
    results.unlink()
    monkeypatch.setattr(study, "finished", lambda job, eval_seeds: None)
    assert ablations.main() == 1
    assert "no training seed has every variant finished" in capsys.readouterr().err
    assert not results.exists()


def test_variants_run_only_their_jobs(tmp_path, monkeypatch, capsys):
    """--variants runs those variants' jobs; RESULTS.md waits until a seed has all six."""
    runs, results = tmp_path / "runs", tmp_path / "RESULTS.md"
    ran = []

    def run_jobs(jobs, eval_seeds, parallel, root):
        ran.extend((j.run_dir.parent.name, j.seed) for j in jobs)
        return {j: None for j in jobs}  # stands for reports: only their count matters here

    monkeypatch.setattr(study, "run_jobs", run_jobs)
    monkeypatch.setattr(study, "finished", lambda job, eval_seeds: None)
    argv = ["run.py", "--settings", "default", "--seeds-train", "1", "2", "--seeds", "4",
            "--runs", str(runs), "--results", str(results), "--variants", "no_vae", "resnet"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert ablations.main() == 0
    assert ran == [("no_vae", 1), ("resnet", 1), ("no_vae", 2), ("resnet", 2)]
    assert "not written: no training seed has every variant finished" in capsys.readouterr().err
    assert not results.exists()
    monkeypatch.setattr(sys, "argv", [*argv[:-3], "--variants", "vae"])
    with pytest.raises(SystemExit):  # argparse: not a variant, with the valid names
        ablations.main()
    err = capsys.readouterr().err
    assert "invalid choice: 'vae'" in err and "no_pose_aug" in err
