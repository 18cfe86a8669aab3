"""Closed-loop evaluation (calligrax.eval) and its figures (calligrax.viz.figures).

The engine tests share ONE module-scoped pair of evaluations (the expert's open-loop replay on
一, 2 seeds x 2 conditions, a 16x16 camera): the engine compile dominates (~50 s on the
2-core CPU), the second evaluation reuses it. References: the KanjiVG rendering of 一 for the
canvas PNGs, hand-placed paths for the x-y plot, hand-computed grid offsets, and the expert's
own plan for the trajectory scores.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import WHOLE_GLYPH, random_params

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli
from calligrax.errors import CheckpointError, ConfigError
from calligrax.eval import agents, episodes
from calligrax.eval import run as eval_run
from calligrax.eval.config import EvalConfig
from calligrax.policy import normalize
from calligrax.policy.config import ModelConfig
from calligrax.task import expert, glyphs, metrics
from calligrax.train import checkpoint, optim
from calligrax.train.config import DataConfig, TrainConfig
from calligrax.viz import figures
from calligrax.world import engine as world_engine
from calligrax.world import render, scene

BOX = glyphs.WritingBox()
TINY_RENDER = render.RenderConfig(16, 16, shadows=False)


# --------------------------------------------------------------------------------------------
# Figures (no engine).


def test_xy_plot_reads_like_the_character():
    # A pen-down stroke 40 mm above the box centre (+x = the character's top), from the
    # character's left (+y) to its right: row (0.5 - 0.4) * 300 = 30, columns 60 .. 240.
    y = np.linspace(0.03, -0.03, 50)
    xy = np.stack([np.full_like(y, 0.42 + 0.04), y], axis=1)
    down = np.ones(50, bool)
    down[:5] = False  # the first 5 points (columns 60 .. 76) are pen-up: not drawn
    # A rollout 20 mm below the centre (row 0.7 * 300 = 210).
    roll = xy - [0.06, 0.0]
    image = figures.xy_plot(xy, down, [(roll, np.ones(50, bool))], BOX, 300)
    assert image.shape == (300, 300, 3) and image.dtype == np.uint8
    blue = np.all(np.abs(image.astype(int) - figures.EXPERT_RGB) < 40, axis=-1)
    red = np.all(np.abs(image.astype(int) - figures.ROLLOUT_RGB) < 40, axis=-1)
    rows, cols = np.nonzero(blue)
    assert abs(rows.mean() - 30) < 1.5
    assert 78 <= cols.min() <= 84 and 236 <= cols.max() <= 242
    rows, cols = np.nonzero(red)
    assert abs(rows.mean() - 210) < 1.5 and cols.min() <= 62
    titled = figures.xy_plot(xy, down, [], BOX, 300, title="U+4E00")
    assert titled.shape[0] > 300


def test_pen_down_segments():
    xy = np.arange(16.0).reshape(8, 2)
    down = np.array([1, 1, 0, 0, 1, 0, 1, 1], bool)
    segs = figures.pen_down_segments(xy, down)
    assert [s[:, 0].tolist() for s in segs] == [[0, 2], [8], [12, 14]]
    assert figures.pen_down_segments(xy, np.zeros(8, bool)) == []
    with pytest.raises(ConfigError):
        figures.pen_down_segments(xy, down[:3])


def test_grid_places_tiles_row_by_row():
    tiles = [np.full((10, 12, 3), v, np.uint8) for v in (10, 20, 30)]
    image = figures.grid(tiles, cols=2, pad=4, frames=[None, (0, 255, 0), None])
    # 2 columns, 2 rows of 10x12 tiles with 4 px between and around.
    assert image.shape == (4 + 2 * 14, 4 + 2 * 16, 3)
    assert np.all(image[4:14, 4:16] == 10)
    assert np.all(image[8:10, 24:26] == 20)  # inside the second tile, within its frame
    assert np.all(image[4, 20:32] == (0, 255, 0))  # its frame
    assert np.all(image[18:28, 4:16] == 30)  # row 2, column 1
    assert np.all(image[18:28, 20:32] == 255)  # the empty cell stays white
    grey = figures.grid([np.zeros((5, 5), np.uint8)], cols=3, labels=["a"])
    assert grey.ndim == 3 and grey.shape[1] == 4 + 9
    with pytest.raises(ConfigError, match="differ in shape"):
        figures.grid([tiles[0], np.zeros((3, 3), np.uint8)], cols=2)


def test_save_png_keeps_rgb_order_and_grey(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red
    figures.save_png(tmp_path / "a.png", rgb)
    back = cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED)
    assert back.shape == (4, 6, 3) and np.all(back[..., 2] == 200) and np.all(back[..., 0] == 0)
    grey = np.arange(24, dtype=np.uint8).reshape(4, 6)
    figures.save_png(tmp_path / "sub" / "g.png", grey)
    np.testing.assert_array_equal(
        cv2.imread(str(tmp_path / "sub" / "g.png"), cv2.IMREAD_UNCHANGED), grey
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "sub"]  # no temp files


def test_mp4_round_trip(tmp_path):
    path = tmp_path / "v.mp4"
    with figures.Mp4Writer(path, 20.0, (32, 24)) as writer:
        for k in range(6):
            frame = np.zeros((24, 32, 3), np.uint8)
            frame[..., 0] = 40 * k  # red ramps up
            writer.write(frame)
        with pytest.raises(ConfigError, match="expected uint8"):
            writer.write(np.zeros((32, 24, 3), np.uint8))
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 6 and frames[0].shape == (24, 32, 3)
    assert abs(float(frames[5][..., 2].mean()) - 200) < 12  # BGR on disk: red is channel 2
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]


def test_mp4_interrupted_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with figures.Mp4Writer(tmp_path / "v.mp4", 20.0, (16, 16)) as writer:
            writer.write(np.zeros((16, 16, 3), np.uint8))
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# Host-side pieces of the evaluation (no engine).


@functools.cache
def _reference_plan() -> expert.Plan:
    return agents.expert_reference(scene.load_model(), glyphs.load_glyph("一"), BOX)


def test_score_episode_against_the_expert_itself():
    glyph = glyphs.load_glyph("一")
    plan = _reference_plan()
    cfg = EvalConfig(seeds=1)
    # The reference rendering at the expert's ink width is a perfect canvas.
    width = cfg.score.reference_width_mm / 100.0 * glyphs.KANJIVG_SIZE
    perfect = glyphs.render_reference(glyph, 200, width)
    paper_z = float(scene.PAPER_CENTER[2])
    tip = plan.pose_Tx7[:, :3].copy()
    s = episodes.score_episode(tip, perfect, glyph, plan, paper_z, cfg)
    assert s["completion"] and s["finite"] and not s["departed"]
    assert s["dtw_mm"] == pytest.approx(0.0, abs=1e-9)
    assert s["first_departure_step"] == -1
    assert s["pen_down_steps"] == plan.pen_down_T.sum()

    # 6 mm sideways from step 100 on: departs exactly there (tolerance 5 mm).
    t0 = int(np.argmax(plan.pen_down_T))
    moved = tip.copy()
    moved[100:, 1] += 0.006
    assert t0 < 100
    s = episodes.score_episode(moved, perfect, glyph, plan, paper_z, cfg)
    assert s["first_departure_step"] == 100 and s["departed"] and s["dtw_mm"] > 0

    # Starting 3 cm away (a perturbed initial pose) is not a departure: the approach is left out.
    start = tip.copy()
    start[:t0, 0] += 0.03
    assert (
        episodes.score_episode(start, perfect, glyph, plan, paper_z, cfg)["first_departure_step"]
        == -1
    )

    # A diverged path: scored up to the first non-finite step, departed there.
    broken = tip.copy()
    broken[120:] = np.nan
    s = episodes.score_episode(broken, perfect, glyph, plan, paper_z, cfg)
    assert not s["finite"] and s["first_departure_step"] == 120

    # Never touching the paper: no DTW (NaN, written as null).
    lifted = tip + [0, 0, 0.01]
    blank = np.full((200, 200), 255, np.uint8)
    s = episodes.score_episode(lifted, blank, glyph, plan, paper_z, cfg)
    assert np.isnan(s["dtw_mm"]) and not s["completion"] and s["pen_down_steps"] == 0


def test_groups_pad_to_one_shape():
    assert [g.tolist() for g in episodes.rollout_groups(5, None)] == [[0, 1, 2, 3, 4]]
    assert [g.tolist() for g in episodes.rollout_groups(5, 2)] == [[0, 1], [2, 3], [4, 4]]
    assert [g.tolist() for g in episodes.rollout_groups(4, 9)] == [[0, 1, 2, 3]]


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
    out = episodes.nan_to_none({"a": float("nan"), "b": (1, np.float32(2.5)), "c": np.bool_(True)})
    assert json.dumps(out) == '{"a": null, "b": [1, 2.5], "c": true}'


def test_out_dir_is_never_overwritten(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "report.json").write_text("{}")
    with pytest.raises(ConfigError, match="not empty"):
        eval_run.prepare_out_dir(tmp_path / "r")
    assert eval_run.prepare_out_dir(tmp_path / "new" / "deep").is_dir()


# --------------------------------------------------------------------------------------------
# Checkpoints (tiny fake ones; nothing compiles).

TINY_MODEL = ModelConfig(
    image_size=16, channels=(4, 8), fpn_channels=4, glyph_size=16, glyph_channels=(4,),
    glyph_dim=4, encoder_hidden=8, latent_dim=4, lstm_hidden=8, decoder_hidden=8, window=3,
    **WHOLE_GLYPH,
)  # fmt: skip
NORM = normalize.Normalization(
    pose_mean_3=jnp.array([0.42, 0.0, 0.01], jnp.float32),
    pose_std_3=jnp.array([0.03, 0.03, 0.01], jnp.float32),
)


def tiny_config(characters: str = "一人", **model_overrides) -> TrainConfig:
    return TrainConfig(
        data=DataConfig(characters=characters),
        model=dataclasses.replace(TINY_MODEL, **model_overrides),
        steps=10,
        name="tiny",
    )


def save_fake_checkpoint(run_dir, cfg: TrainConfig, step: int = 10):
    """A checkpoint of random parameters with the config's shapes (`helpers.random_params`:
    built from shapes, no compile)."""
    params = random_params(cfg.model)
    params_spec = jax.eval_shape(lambda: params)
    layout = optim.ParamLayout.of(params_spec)
    optimizer = optim.make_optimizer(cfg.optim, cfg.steps, layout)
    opt_spec = jax.eval_shape(optimizer.init, jax.ShapeDtypeStruct((layout.size,), jnp.float32))
    opt_state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), opt_spec)
    run_dir.mkdir(parents=True, exist_ok=True)
    return checkpoint.save_checkpoint(
        run_dir, step, params, opt_state, jax.random.key(1), cfg, NORM
    )


def test_mismatched_checkpoints_are_refused(tmp_path):
    cfg = tiny_config()
    path = save_fake_checkpoint(tmp_path / "run", cfg)
    ckpt = checkpoint.load_checkpoint(path)
    assert eval_run.check_compatible(ckpt.config, TINY_RENDER, None, path) == "一人"
    assert eval_run.check_compatible(ckpt.config, TINY_RENDER, "人人", path) == "人"
    with pytest.raises(CheckpointError, match=r"trained on '一人', not on '永'"):
        eval_run.check_compatible(ckpt.config, TINY_RENDER, "一永", path)
    with pytest.raises(
        CheckpointError, match=r"sees 16x16 camera images .* renders 24x24 \(the demonstrations"
    ):
        eval_run.check_compatible(ckpt.config, render.RenderConfig(24, 24), None, path)
    # The default evaluation camera is the demonstrations' 64x64: refused before any engine.
    with pytest.raises(CheckpointError, match="renders 64x64"):
        eval_run.evaluate_checkpoint(tmp_path / "run", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_refuses_in_one_line(tmp_path, capsys):
    save_fake_checkpoint(tmp_path / "run", tiny_config(image_size=64))
    argv = ["--checkpoint", str(tmp_path / "run"), "--characters", "永", "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(eval_run.main, argv)
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: checkpoint") and "'永'" in err
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(eval_run.main, ["--seeds", "0"])
    assert exit_info.value.code == 1
    assert "EvalConfig.seeds=0" in capsys.readouterr().err


def test_latest_run(tmp_path):
    with pytest.raises(CheckpointError, match="run `make train` first"):
        eval_run.latest_run(tmp_path / "runs")
    cfg = tiny_config()
    old = save_fake_checkpoint(tmp_path / "runs" / "b-old", cfg)
    new = save_fake_checkpoint(tmp_path / "runs" / "a-new", cfg)
    (tmp_path / "runs" / "eval-expert-x").mkdir()  # no checkpoint: not a run
    t = os.stat(new / checkpoint.META_FILE).st_mtime
    os.utime(old / checkpoint.META_FILE, (t - 100, t - 100))
    assert eval_run.latest_run(tmp_path / "runs") == tmp_path / "runs" / "a-new"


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


def test_report_layout(expert_runs):
    result, _ = expert_runs
    out = result.out_dir
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    canvases = [f"canvases/04e00/{c}/{s}.png" for c in ("nominal", "perturbed") for s in (3, 4)]
    assert files == sorted(
        [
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
    assert entry["episode_steps"] == int(np.ceil(1.25 * _reference_plan().num_steps))
    md = (out / "REPORT.md").read_text()
    assert "| 一 (U+4E00) | nominal (identical) | 2/2 | 1.00 | [0.34, 1.00] |" in md
    # Wall times only in timing.json.
    assert "seconds" not in (out / "report.json").read_text()
    timing = json.loads((out / "timing.json").read_text())
    assert timing["rollouts"][0]["episodes"] == 2 * SEEDS and timing["total_s"] > 0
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
    assert entry["nominal_identical"]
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
    path = save_fake_checkpoint(run, tiny_config())
    offline = {"val": {"一": {"trans_rmse_mm": 1.5, "hold_rmse_mm": 3.0}}}
    (run / "report.json").write_text(json.dumps({"step": 10, "offline": offline}))
    cfg = EvalConfig(seeds=1, max_steps=12, video=False, plot_seeds=1, grid_seeds=1)
    result = eval_run.evaluate_checkpoint(
        run, cfg, characters="一", out=tmp_path / "out", engine=engine, progress=False
    )
    report = result.report
    assert report["agent"] == "policy" and report["source"]["path"] == str(path)
    assert report["source"]["step"] == 10
    entry = report["per_character"]["一"]
    assert entry["episode_steps"] == 12 and len(entry["perturbed"]["episodes"]) == 1
    shift = report["distribution_shift"]["一"]
    assert shift["offline_val_trans_rmse_mm"] == 1.5
    assert (tmp_path / "out" / "canvases/04e00/perturbed/0.png").is_file()
