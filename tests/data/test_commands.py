"""Tests of the `python -m calligrax.data` CLI: check and sheet."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calligrax.cli import run_main
from calligrax.data import sheet as data_sheet
from calligrax.data.__main__ import main
from calligrax.data.demo import Demo, demo_path
from calligrax.data.folders import check_dir
from calligrax.data.recordings import write_demo
from calligrax.data.sheet import SHEET_LABEL_H, SHEET_PAD, sheet_size

T, H, W = 5, 16, 16
CANVAS = 24


def make_demo(char: str, seed: int) -> Demo:
    rng = np.random.default_rng(seed)
    quat_Tx4 = rng.normal(size=(T, 4))
    quat_Tx4 /= np.linalg.norm(quat_Tx4, axis=1, keepdims=True)
    return Demo(
        char=char,
        style_seed=seed,
        perturbation_seed=seed,
        lighting_scale=1.0,
        pose_scale=1.0,
        control_hz=20.0,
        pose_Tx7=np.concatenate([rng.normal(size=(T, 3)), quat_Tx4], axis=1).astype(np.float32),
        image_TxHxWx3=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        qpos_Tx7=np.zeros((T, 7), np.float32),
        compression_T=np.zeros(T, np.float32),
        canvas_HxW=rng.integers(0, 256, (CANVAS, CANVAS), dtype=np.uint8),
        version="test",
    )


@pytest.fixture
def demo_dir(tmp_path: Path) -> Path:
    root = tmp_path / "demos"
    for char, index, seed in [("永", 0, 0), ("永", 1, 1), ("永", 2, 2), ("一", 0, 3)]:
        write_demo(demo_path(root, char, index), make_demo(char, seed))
    return root


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONIOENCODING": "utf-8"}
    return subprocess.run(
        [sys.executable, "-m", "calligrax.data", *args],
        capture_output=True,
        text=True,
        encoding="utf-8",
        env=env,
        timeout=60,
        check=False,
    )


def test_check_ok(demo_dir: Path, capsys) -> None:
    assert main(["check", str(demo_dir)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines[:-1]] == [
        "04e00_000.mcap",
        "06c38_000.mcap",
        "06c38_001.mcap",
        "06c38_002.mcap",
    ]
    assert lines[-1].startswith("ok: 4 files, 2 characters (一永), 20 steps, ")


def test_check_bad_file_exit_code_and_message(demo_dir: Path) -> None:
    bad = demo_path(demo_dir, "永", 1)
    raw = bad.read_bytes()
    bad.write_bytes(raw[: len(raw) // 2])
    result = run_cli("check", str(demo_dir))
    assert result.returncode == 1
    assert result.stderr.startswith(f"error: {bad}: truncated MCAP file")
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert result.stdout == ""


def run_in_process(capsys, *args: str) -> tuple[int, str]:
    """Runs the CLI through `run_main` in this process: (exit code, stderr)."""
    with pytest.raises(SystemExit) as exit_info:
        run_main(main, list(args))
    return exit_info.value.code, capsys.readouterr().err


def test_check_usage_errors(tmp_path: Path, capsys) -> None:
    assert run_in_process(capsys, "check", str(tmp_path / "missing")) == (
        1,
        f"error: {tmp_path}/missing: no such directory (looked for {tmp_path}/missing/*.mcap)\n",
    )
    assert run_in_process(capsys, "check", str(tmp_path)) == (
        1,
        f"error: {tmp_path}: no demonstrations (no files match {tmp_path}/*.mcap)\n",
    )
    code, err = run_in_process(capsys, "frobnicate")
    assert code == 2
    assert "invalid choice: 'frobnicate'" in err


def test_sheet_size_and_pixels(demo_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "sheets" / "sheet.png"
    cell = 32
    assert (
        main(
            ["sheet", str(demo_dir), "--out", str(out), "--per-character", "2", "--cell", str(cell)]
        )
        == 0
    )
    assert os.listdir(out.parent) == ["sheet.png"]
    sheet = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[..., ::-1]
    # 2 characters, 2 tiles a row; by hand: 4 + 2 * (16 + 32 + 4) = 108 high,
    # 4 + 2 * (2 * 32 + 4) = 140 wide.
    assert sheet.shape == (108, 140, 3) == (*sheet_size(2, 2, cell), 3)

    # Row 0 is 一 (U+4E00 < U+6C38), row 1 is 永; only 永's first 2 of 3 files are drawn.
    last_frame = make_demo("永", 1).image_TxHxWx3[-1]
    top = SHEET_PAD + (SHEET_LABEL_H + cell + SHEET_PAD) + SHEET_LABEL_H
    left = SHEET_PAD + (2 * cell + SHEET_PAD)
    camera = sheet[top : top + cell, left : left + cell]
    # Nearest-neighbour 2x upscale of the 16x16 frame, true RGB colours.
    np.testing.assert_array_equal(camera, last_frame.repeat(2, axis=0).repeat(2, axis=1))
    canvas = sheet[top : top + cell, left + cell : left + 2 * cell]
    expected = make_demo("永", 1).canvas_HxW
    expected = cv2.resize(expected, (cell, cell), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(canvas, np.repeat(expected[..., None], 3, axis=2))
    # Row 0 has one demonstration: its second tile is background.
    assert (sheet[SHEET_PAD + SHEET_LABEL_H :, left:][:cell] == data_sheet._BACKGROUND).all()
    # The label strip has dark text pixels.
    assert (sheet[SHEET_PAD : SHEET_PAD + SHEET_LABEL_H, SHEET_PAD:left] < 100).any()


def test_sheet_shrinks_large_canvases(demo_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.png"
    assert main(["sheet", str(demo_dir), "--out", str(out), "--cell", "8"]) == 0
    assert cv2.imread(str(out)).shape == (*sheet_size(2, 4, 8), 3)


def test_sheet_usage_errors(demo_dir: Path, tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "s.png")
    assert run_in_process(capsys, "sheet", str(demo_dir), "--out", out, "--per-character", "0") == (
        1,
        "error: --per-character 0: expected >= 1\n",
    )
    assert run_in_process(capsys, "sheet", str(demo_dir), "--out", str(tmp_path / "s.jpg")) == (
        1,
        f"error: --out {tmp_path}/s.jpg: expected a .png file name\n",
    )
    (tmp_path / "dir.png").mkdir()
    assert run_in_process(capsys, "sheet", str(demo_dir), "--out", str(tmp_path / "dir.png")) == (
        1,
        f"error: --out {tmp_path}/dir.png is a folder: give a .png file name\n",
    )
    for cell in ("7", "99999999999999999999"):  # a sheet too large to allocate
        assert run_in_process(capsys, "sheet", str(demo_dir), "--out", out, "--cell", cell) == (
            1,
            f"error: --cell {cell}: expected 8 to 1024 px\n",
        )
    code, err = run_in_process(capsys, "sheet", str(demo_dir))
    assert code == 2
    assert "the following arguments are required: --out" in err
    assert sorted(os.listdir(tmp_path)) == ["demos", "dir.png"]


def test_check_many_files_with_progress(tmp_path: Path, capsys) -> None:
    first = write_demo(demo_path(tmp_path, "永", 0), make_demo("永", 0))
    for index in range(1, 25):
        demo_path(tmp_path, "永", index).write_bytes(first.read_bytes())
    lines = check_dir(tmp_path, progress=True)
    assert len(lines) == 26 and lines[-1].startswith("ok: 25 files, 1 characters (永), 125 steps")
    assert "check:" in capsys.readouterr().err  # the tqdm bar
