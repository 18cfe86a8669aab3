"""Closed-loop evaluation (calligrax.eval) and its figures (calligrax.viz.figures).

The engine tests share ONE module-scoped pair of evaluations (the expert's open-loop replay on
一, 2 seeds x 2 conditions, a 16x16 camera): the engine compile dominates (~50 s on the
2-core CPU), the second evaluation reuses it. References: the KanjiVG rendering of 一 for the
canvas PNGs, hand-placed paths for the x-y plot, hand-computed grid offsets, and the expert's
own plan for the trajectory scores.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from helpers import reference_plan, run_processes, save_fake_checkpoint, tiny_policy_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli, io
from calligrax.errors import CheckpointError, ConfigError, UnknownCharacterError
from calligrax.eval import __main__ as eval_cli
from calligrax.eval import agents, checkpoints
from calligrax.eval import run as eval_run
from calligrax.eval.config import EvalConfig
from calligrax.eval.report import report_markdown, shift_table
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs, metrics
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import perturb, render, scene

BOX = glyphs.WritingBox()
TINY_RENDER = render.RenderConfig(16, 16, shadows=False)


def test_out_dir_is_never_overwritten(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "report.json").write_text("{}")
    with pytest.raises(ConfigError, match="not empty"):
        eval_run.prepare_out_dir(tmp_path / "r")
    assert not eval_run.prepare_out_dir(tmp_path / "new" / "deep").exists()  # checks only


def test_the_out_folder_is_claimed_before_any_rollout(tmp_path):
    class Untouchable:
        def __getattr__(self, name):
            raise AssertionError(f"the engine was used ({name}) before --out was checked")

    agent = agents.Agent("policy", None, None)
    (tmp_path / "busy").mkdir()
    with io.FolderLock(tmp_path / "busy", "--out"):  # another evaluation writes there
        with pytest.raises(ConfigError, match="busy is being written by process"):
            eval_run.evaluate(Untouchable(), agent, "一", EvalConfig(seeds=1), tmp_path / "busy")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        eval_run.evaluate(Untouchable(), agent, "一", EvalConfig(seeds=1), tmp_path / "file")


# --------------------------------------------------------------------------------------------
# Checkpoints (tiny fake ones; nothing compiles).


def test_mismatched_checkpoints_are_refused_and_any_kanjivg_character_accepted(tmp_path):
    cfg = tiny_policy_config()
    path = save_fake_checkpoint(tmp_path / "run", cfg)
    ckpt = checkpoint.load_checkpoint(path)
    assert checkpoints.check_compatible(ckpt.config, TINY_RENDER, None, path) == "一人"
    assert checkpoints.check_compatible(ckpt.config, TINY_RENDER, "人人", path) == "人"
    # A glyph-conditioned policy may be shown characters it never saw, not ones KanjiVG lacks.
    assert checkpoints.check_compatible(ckpt.config, TINY_RENDER, "一永花", path) == "一永花"
    with pytest.raises(UnknownCharacterError, match=r"'Ω' \(U\+03A9\) is not in KanjiVG"):
        checkpoints.check_compatible(ckpt.config, TINY_RENDER, "一Ω", path)
    with pytest.raises(
        CheckpointError, match=r"sees 16x16 camera images .* renders 24x24 \(the demonstrations"
    ):
        checkpoints.check_compatible(ckpt.config, render.RenderConfig(24, 24), None, path)
    # The default evaluation camera is the demonstrations' 64x64: refused before any engine.
    with pytest.raises(CheckpointError, match="renders 64x64"):
        eval_run.evaluate_checkpoint(tmp_path / "run", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_refuses_in_one_line(tmp_path, capsys):
    save_fake_checkpoint(tmp_path / "run", tiny_policy_config(image_size=64))
    argv = ["--checkpoint", str(tmp_path / "run"), "--characters", "永Ω", "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(eval_cli.main, argv)
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: character 'Ω'") and "KanjiVG" in err
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(eval_cli.main, ["--seeds", "0"])
    assert exit_info.value.code == 1
    assert "EvalConfig.seeds=0" in capsys.readouterr().err


def test_latest_run(tmp_path):
    with pytest.raises(CheckpointError, match="run `make train` first"):
        checkpoints.latest_run(tmp_path / "runs")
    cfg = tiny_policy_config()
    old = save_fake_checkpoint(tmp_path / "runs" / "b-old", cfg)
    new = save_fake_checkpoint(tmp_path / "runs" / "a-new", cfg)
    (tmp_path / "runs" / "eval-expert-x").mkdir()  # no checkpoint: not a run
    t = os.stat(new / checkpoint.META_FILE).st_mtime
    os.utime(old / checkpoint.META_FILE, (t - 100, t - 100))
    assert checkpoints.latest_run(tmp_path / "runs") == tmp_path / "runs" / "a-new"


# --------------------------------------------------------------------------------------------
# The engine: one module-scoped pair of evaluations.

SEEDS = 2
CFG = EvalConfig(seeds=SEEDS, first_seed=3, plot_seeds=2, grid_seeds=2, video_size=32)


@pytest.fixture(scope="module")
def engine():
    rollout = world_engine.RolloutConfig(record_images=False, render=TINY_RENDER)
    return world_engine.Engine(scene.load_model(), rollout)


@pytest.fixture(scope="module")
def expert_runs(engine, tmp_path_factory):
    base = tmp_path_factory.mktemp("eval")
    agent = agents.expert_agent(engine.model, BOX)
    first = eval_run.evaluate(engine, agent, "一", CFG, base / "a", progress=False)
    again = eval_run.evaluate(engine, agent, "一", CFG, base / "b", progress=False)
    return first, again


@pytest.fixture(scope="module")
def marked_run(engine, expert_runs, tmp_path_factory):
    """The same evaluation told that the agent was trained on 人 (the marks come from
    `trained`, whatever the agent): 一 is unseen. Reuses the compiled rollout."""
    agent = agents.expert_agent(engine.model, BOX)
    out = tmp_path_factory.mktemp("eval") / "marked"
    return eval_run.evaluate(engine, agent, "一", CFG, out, progress=False, trained="人")


def test_report_marks_trained_and_unseen_characters(expert_runs, marked_run):
    plain, _ = expert_runs
    assert "training" not in plain.report["per_character"]["一"]
    assert "summary_by_training" not in plain.report
    report = marked_run.report
    entry = report["per_character"]["一"]
    assert entry["training"] == "unseen"
    groups = report["summary_by_training"]
    assert list(groups) == ["unseen"] and groups["unseen"]["characters"] == "一"
    assert groups["unseen"]["nominal"] == report["summary"]["nominal"]
    md = (marked_run.out_dir / "REPORT.md").read_text()
    assert "| character | training | condition | completed |" in md
    assert "| 一 (U+4E00) | unseen | nominal (2 distinct canvases) | 2/2 | 1.00 |" in md
    assert "| all | unseen | nominal | 2/2 |" in md
    # Both groups: one row per group beside "all". 人 is 一's entry marked trained.
    per_char = {"一": entry, "人": {**entry, "training": "trained", "strokes": 2}}
    both = {
        **report,
        "per_character": per_char,
        "summary": eval_run.summarize(per_char, "一人"),
        **eval_run.training_summaries(per_char, "一人", "人"),
        "distribution_shift": shift_table(list("一人"), per_char, None),
    }
    md = report_markdown(both)
    assert "| 人 (U+4EBA) | trained | perturbed" in md
    assert "| all | trained/unseen | nominal | 4/4 |" in md
    assert "| all trained | trained | nominal | 2/2 |" in md
    assert "| all unseen | unseen | perturbed |" in md


def test_report_layout(expert_runs):
    result, _ = expert_runs
    out = result.out_dir
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    canvases = [f"canvases/04e00/{c}/{s}.png" for c in ("nominal", "perturbed") for s in (3, 4)]
    assert files == sorted(  # the marker stays; the lock is gone once the report is written
        [
            ".calligrax",
            "REPORT.md",
            "report.json",
            "timing.json",
            "rollouts.mp4",
            "figures/xy.png",
            "figures/xy_04e00.png",
            "figures/canvases.png",
            "figures/canvases_04e00.png",
            *canvases,
        ]
    )
    report = json.loads((out / "report.json").read_text())
    entry = report["per_character"]["一"]
    assert [e["seed"] for e in entry["perturbed"]["episodes"]] == [3, 4]
    assert entry["perturbed"]["episodes"][1]["canvas"] == "canvases/04e00/perturbed/4.png"
    assert report["conditions"]["nominal"] == {"lighting_scale": 0.0, "pose_scale": 0.0}
    assert report["conditions"]["perturbed"]["factors"] == list(perturb.FACTORS)
    assert entry["episode_steps"] == int(np.ceil(1.25 * reference_plan().num_steps))
    md = (out / "REPORT.md").read_text()
    assert "| 一 (U+4E00) | nominal (2 distinct canvases) | 2/2 | 1.00 | [0.34, 1.00] |" in md
    # Wall times only in timing.json.
    assert "seconds" not in (out / "report.json").read_text()
    timing = json.loads((out / "timing.json").read_text())
    assert timing["rollouts"][0]["episodes"] == 2 * SEEDS and timing["total_s"] > 0
    assert 0 <= timing["compile_s"] <= timing["rollout_s"]
    # The video: one frame per control step plus one second of the final canvas, 2 rows.
    cap = cv2.VideoCapture(str(out / "rollouts.mp4"))
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    assert count == entry["episode_steps"] + 20
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (64, 64)


def test_canvas_pngs_follow_the_convention(expert_runs):
    result, _ = expert_runs
    path = result.out_dir / "canvases/04e00/nominal/3.png"
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image.shape == (200, 200) and image.dtype == np.uint8  # the 0.1 m box at 0.5 mm
    assert np.median(image) == 255  # white paper
    # Ink where KanjiVG puts 一 (row 0 its top, column 0 its left): the ink's mean row in
    # every column follows the reference's, so the stroke rises to the right by as much (a
    # mirrored or flipped canvas would tilt the other way or sit elsewhere).
    ref = glyphs.render_reference(glyphs.load_glyph("一"), 200) < 128
    ink = image < 128
    rows = np.arange(200)[:, None]
    cols = np.nonzero(ref.any(axis=0))[0][5:-5]
    ref_centre = (rows * ref).sum(0)[cols] / ref.sum(0)[cols]
    ink_centre = (rows * ink).sum(0)[cols] / np.maximum(ink.sum(0)[cols], 1)
    assert ref_centre[0] - ref_centre[-1] > 5  # the reference rises by > 5 px to the right
    assert np.abs(ink_centre - ref_centre).max() < 2.0
    assert (ink & ref).sum() / ref.sum() > 0.9


def test_report_is_deterministic(expert_runs):
    first, again = expert_runs
    a = (first.out_dir / "report.json").read_bytes()
    b = (again.out_dir / "report.json").read_bytes()
    assert a == b
    for rel in ("canvases/04e00/perturbed/4.png", "figures/xy.png", "REPORT.md"):
        assert (first.out_dir / rel).read_bytes() == (again.out_dir / rel).read_bytes()


def test_the_expert_completes_nominal(expert_runs):
    result, _ = expert_runs
    entry = result.report["per_character"]["一"]
    # The arm's repeatability noise makes the nominal seeds two episodes, not one copied.
    assert entry["nominal"]["distinct_canvases"] == 2
    summary = entry["nominal"]["summary"]
    assert summary["completion_rate"] == 1.0 and summary["departed_rate"] == 0.0
    assert summary["completion_ci95"] == pytest.approx(metrics.wilson_interval(2, 2))
    for e in entry["nominal"]["episodes"]:
        assert e["completion"] and e["finite"] and e["dtw_mm"] < 2.0
        assert e["paper_offset_mm"] == [0.0, 0.0, 0.0]
    # Perturbed seeds moved the paper and still touch it.
    for e in entry["perturbed"]["episodes"]:
        assert np.abs(e["paper_offset_mm"]).max() > 0.1 and e["pen_down_steps"] > 10
    assert result.report["summary"]["nominal"]["n"] == SEEDS


@pytest.mark.slow
def test_policy_checkpoint_end_to_end(engine, tmp_path):
    """A random tiny policy through the engine (a second compile: ~1-2 min on the CPU)."""
    run = tmp_path / "run"
    trained = dataclasses.replace(
        tiny_policy_config(),
        rules=PlannerRules(
            rise_before_press=None, max_turn_deg=5.0, lift_at_end=None, lead_on=None, approach=None
        ),
    )
    path = save_fake_checkpoint(run, trained)
    offline = {"val": {"一": {"trans_rmse_mm": 1.5, "hold_rmse_mm": 3.0}}}
    (run / "report.json").write_text(json.dumps({"step": 10, "offline": offline}))
    base = EvalConfig(seeds=1, max_steps=12, video=False, plot_seeds=1, grid_seeds=1)
    cfg = checkpoints.eval_config(["rules.press_step=none"], run, base)
    result = eval_run.evaluate_checkpoint(
        run, cfg, characters="一永", out=tmp_path / "out", engine=engine, progress=False
    )
    report = result.report
    # The run's rules, with rules.press_step on top; the config holds them nowhere else.
    assert "rules" not in report["config"]
    planner_rules = report["rules"]["planner"]
    assert planner_rules["rise_before_press"] is None and planner_rules["max_turn_deg"] == 5.0
    assert planner_rules["press_step"] is None and planner_rules["press"] is True
    assert report["agent"] == "policy" and report["source"]["path"] == str(path)
    assert report["source"]["step"] == 10
    # Trained on 一人: 一 is trained, 永 unseen.
    assert [report["per_character"][c]["training"] for c in "一永"] == ["trained", "unseen"]
    assert report["summary_by_training"]["unseen"]["characters"] == "永"
    entry = report["per_character"]["一"]
    assert entry["episode_steps"] == 12 and len(entry["perturbed"]["episodes"]) == 1
    shift = report["distribution_shift"]["一"]
    assert shift["offline_val_trans_rmse_mm"] == 1.5
    assert (tmp_path / "out" / "canvases/04e00/perturbed/0.png").is_file()


SHARDED = """
import sys
import calligrax
import jax
from calligrax.eval import agents, run
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.world import engine, render, scene

assert len(jax.local_devices()) == 3
cfg = EvalConfig(seeds=2, first_seed=3, plot_seeds=2, grid_seeds=2, video_size=32)
rollout = engine.RolloutConfig(
    record_images=False, render=render.RenderConfig(16, 16, shadows=False)
)
eng = engine.Engine(scene.load_model(), rollout)
agent = agents.expert_agent(eng.model, glyphs.WritingBox())
run.evaluate(eng, agent, "一", cfg, sys.argv[1], progress=False)
"""


TWO_PROCESSES = SHARDED.replace(
    "import jax\n", "import jax\nfrom calligrax import devices\ndevices.initialize()\n"
).replace("assert len(jax.local_devices()) == 3", "assert jax.process_count() == 2")


def _assert_same_report(a, b, where="report"):
    """Equal JSON, floats to 1e-3 mm-scale round-off (XLA's CPU arithmetic varies with shapes)."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_same_report(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_report(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-3, abs=1e-3), where
    else:
        assert a == b, where


def test_seeds_sharded_over_devices_give_the_same_report(expert_runs, tmp_path):
    # Three CPU devices: the 4 episodes are padded to 6 and sharded 2 per device. Per-seed
    # results are not bit-identical across batch shapes (docs/decisions.md#seed-sharding):
    # every count, flag and identity must agree, every float to round-off.
    one_device, _ = expert_runs
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    out = subprocess.run(
        [sys.executable, "-c", SHARDED, str(tmp_path / "sharded")],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    sharded = json.loads((tmp_path / "sharded" / "report.json").read_text())
    _assert_same_report(json.loads((one_device.out_dir / "report.json").read_text()), sharded)


@pytest.mark.slow
def test_two_processes_give_the_same_report(expert_runs, tmp_path):
    # Two jax.distributed processes over localhost: each rolls out every other episode, and
    # process 0 alone writes the report, which must agree with one process's.
    one_device, _ = expert_runs
    run_processes([sys.executable, "-c", TWO_PROCESSES, str(tmp_path / "two")])
    two = json.loads((tmp_path / "two" / "report.json").read_text())
    _assert_same_report(json.loads((one_device.out_dir / "report.json").read_text()), two)
