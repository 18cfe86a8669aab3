"""`python -m calligrax.write`: one character written once by a checkpoint's policy.

The refusals need no engine. The writing itself runs a tiny random policy (16x16 camera) and
the expert's replay in a small engine: one compilation each (~1 min apiece on the 2-core CPU),
so those tests are slow. References: the KanjiVG rendering of 一 for the PNG's orientation,
`calligrax.expert`'s PNG conventions (200x200 grey, 255 paper), the video's frame count.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers import save_fake_checkpoint, tiny_policy_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli
from calligrax import write as write_cli
from calligrax.eval import agents, write
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.world import engine as world_engine
from calligrax.world import render, scene


def refusal(argv, capsys) -> str:
    """The one line `python -m calligrax.write ARGV` prints on stderr when it exits 1."""
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(write_cli.main, argv)
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    return err


def test_mistakes_are_refused_in_one_line_before_anything_is_written(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    save_fake_checkpoint(run, tiny_policy_config())
    out = tmp_path / "w.png"
    err = refusal(["Ω", "--out", str(out), "--checkpoint", str(run)], capsys)
    assert "'Ω' (U+03A9) is not in KanjiVG" in err
    err = refusal(["永人", "--out", str(out), "--checkpoint", str(run)], capsys)
    assert "exactly one character" in err and "'永人'" in err
    err = refusal(["永", "--out", str(tmp_path / "w.jpg"), "--checkpoint", str(run)], capsys)
    assert "expected a .png file name" in err
    (tmp_path / "file").write_text("x")
    err = refusal(["永", "--out", str(tmp_path / "file" / "w.png")], capsys)
    assert "--out" in err and "file" in err
    err = refusal(["永", "--out", str(out), "--video", str(tmp_path / "v.gif")], capsys)
    assert "--video" in err and ".mp4" in err
    err = refusal(["永", "--out", str(out), "--checkpoint", str(tmp_path / "nope")], capsys)
    assert "nope" in err
    monkeypatch.chdir(tmp_path)  # no runs/ here: the default checkpoint is missing
    err = refusal(["永", "--out", str(out)], capsys)
    assert "no checkpoint under runs/" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "run"]


def test_the_policy_writes_with_its_checkpoints_rules(tmp_path, monkeypatch):
    """As evaluation: the run's own `TrainConfig.rules` unless others are given."""
    run = tmp_path / "run"
    cfg = tiny_policy_config()
    save_fake_checkpoint(run, cfg)
    seen = []
    monkeypatch.setattr(write, "policy_agent", lambda *args: seen.append(args[-1]))
    blank = write.Written("永", "unseen", np.full((200, 200), 255, np.uint8), {}, 1)
    monkeypatch.setattr(write, "write_character", lambda *args, **kw: blank)
    rollout = world_engine.RolloutConfig(render=render.RenderConfig(16, 16, shadows=False))
    engine = SimpleNamespace(cfg=rollout)
    write.write_checkpoint(run, "永", tmp_path / "a.png", engine=engine, progress=False)
    other = dataclasses.replace(cfg.rules, max_turn_deg=9.0)
    write.write_checkpoint(run, "永", tmp_path / "b.png", engine=engine, rules=other)
    assert seen == [cfg.rules, other] and cfg.rules.lift_at_end is None


def test_the_command_sets_rules_over_the_checkpoints(tmp_path, monkeypatch, capsys):
    """`--rules FIELD=VALUE` as eval's: over the checkpoint's own; a bad one refused first."""
    run = tmp_path / "run"
    cfg = tiny_policy_config()
    save_fake_checkpoint(run, cfg)
    seen = []

    def writes(path, char, out, video=None, cfg=None, engine=None, rules=None, progress=True):
        seen.append(rules)
        scores = {"chamfer_mm": 1.0, "ink_fraction": 0.1, "num_strokes": 5, "completion": True,
                  "strokes_covered": 5, "stray_fraction": 0.0}  # fmt: skip
        return write.Written(char, "unseen", np.full((200, 200), 255, np.uint8), scores, 1)

    monkeypatch.setattr(write, "write_checkpoint", writes)
    out = str(tmp_path / "w.png")
    assert write_cli.main(["永", "--out", out, "--checkpoint", str(run)]) == 0
    assert write_cli.main(["永", "--out", out, "--checkpoint", str(run), "--rules",
                           "max_turn_deg=9", "--rules", "press_step=none"]) == 0  # fmt: skip
    want = dataclasses.replace(cfg.rules, max_turn_deg=9.0, press_step=None)
    assert seen == [None, want] and cfg.rules.lift_at_end is None  # the checkpoint's, not ours
    capsys.readouterr()
    err = refusal(["永", "--out", out, "--checkpoint", str(run), "--rules", "nope=1"], capsys)
    assert "nope" in err and len(seen) == 2


# --------------------------------------------------------------------------------------------
# The writing (slow: a compilation per agent).

CFG = EvalConfig(max_steps=12, video_size=32)


@pytest.fixture(scope="module")
def engine():
    rollout = world_engine.RolloutConfig(
        record_images=False, render=render.RenderConfig(16, 16, shadows=False)
    )
    return world_engine.Engine(scene.load_model(), rollout)


@pytest.fixture(scope="module")
def policy_writes(engine, tmp_path_factory):
    base = tmp_path_factory.mktemp("write")
    save_fake_checkpoint(base / "run", tiny_policy_config())  # trained on 一人
    out, video = base / "out" / "written.png", base / "out" / "written.mp4"
    written = write.write_checkpoint(
        base / "run", "永", out, video, CFG, engine=engine, progress=False
    )
    return written, out, video


@pytest.mark.slow
def test_the_policy_writes_a_png_and_a_video(policy_writes):
    written, out, video = policy_writes
    assert written.char == "永" and written.training == "unseen" and written.steps == 12
    assert {"completion", "chamfer_mm", "strokes_covered"} <= set(written.scores)
    assert written.scores["num_strokes"] == 5
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    # calligrax.expert's convention: the 0.1 m box at 0.5 mm/px, grey, 255 paper.
    assert image.shape == (200, 200) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, written.box_HxW)
    assert np.median(image) == 255
    cap = cv2.VideoCapture(str(video))
    # One frame per control step, then one second (20 frames) of the final canvas; the
    # scene beside its writing box.
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 + 20
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (64, 32)
    assert sorted(p.name for p in out.parent.iterdir()) == ["written.mp4", "written.png"]


@pytest.mark.slow
def test_the_writing_box_reads_as_the_character(engine):
    """Written by the expert's replay (the policy is random): the ink of 一 lies where KanjiVG
    puts it, row 0 its top, column 0 its left, as `calligrax.expert` draws it."""
    agent = agents.expert_agent(engine.model)
    written = write.write_character(engine, agent, "一", EvalConfig(), progress=False)
    assert written.training is None and written.scores["completion"]
    ref = glyphs.render_reference(glyphs.load_glyph("一"), 200) < 128
    ink = written.box_HxW < 128
    rows = np.arange(200)[:, None]
    cols = np.nonzero(ref.any(axis=0))[0][5:-5]
    ref_centre = (rows * ref).sum(0)[cols] / ref.sum(0)[cols]
    ink_centre = (rows * ink).sum(0)[cols] / np.maximum(ink.sum(0)[cols], 1)
    assert ref_centre[0] - ref_centre[-1] > 5  # 一 rises to the right by > 5 px
    assert np.abs(ink_centre - ref_centre).max() < 2.0
    assert (ink & ref).sum() / ref.sum() > 0.9
