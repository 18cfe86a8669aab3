"""Folders of demonstrations: listing, reading and checking them."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Iterable
from pathlib import Path

from calligrax.data.demo import DEMO_NAME_RE, Demo
from calligrax.data.recordings import read_demo
from calligrax.errors import RecordingError


def _demo_files(directory: str | os.PathLike) -> list[Path]:
    directory = Path(directory)
    pattern = directory / "*.mcap"
    if not directory.is_dir():
        raise RecordingError(f"{directory}: no such directory (looked for {pattern})")
    files = sorted(p for p in directory.glob("*.mcap") if p.is_file())
    if not files:
        raise RecordingError(f"{directory}: no demonstrations (no files match {pattern})")
    return files


def file_codepoint(path: str | os.PathLike) -> int | None:
    """The code point a `demo_path` file name encodes, or None for another name."""
    match = DEMO_NAME_RE.match(Path(path).name)
    return int(match.group(1), 16) if match else None


def read_checked(path: str | os.PathLike) -> Demo:
    """`read_demo`, and the character inside must be the one its file name encodes."""
    path = Path(path)
    demo = read_demo(path)
    codepoint = file_codepoint(path)
    if codepoint is not None and codepoint != ord(demo.char):
        raise RecordingError(
            f"{path}: holds {demo.char!r} ({ord(demo.char):05x}) but its name says {codepoint:05x}"
        )
    return demo


def list_demos(directory: str | os.PathLike, characters: Iterable[str] | None = None) -> list[Path]:
    """The demonstration files `*.mcap` of `directory`, sorted by name.

    Args:
      directory: folder of demonstration files.
      characters: keep only files whose `demo_path` name encodes one of these characters.

    Raises:
      RecordingError: if the directory is missing, has no `*.mcap` files, or has none of a
        requested character.
    """
    files = _demo_files(directory)
    if characters is None:
        return files
    wanted = list(dict.fromkeys(characters))
    if not all(isinstance(c, str) and len(c) == 1 for c in wanted):
        raise RecordingError(f"characters {wanted!r}: expected single characters")
    by_cp = {ord(c): c for c in wanted}
    kept = [p for p in files if file_codepoint(p) in by_cp]
    missing = set(wanted) - {by_cp[file_codepoint(p)] for p in kept}
    if missing:
        names = ", ".join(f"{c} ({ord(c):05x}_*.mcap)" for c in sorted(missing))
        raise RecordingError(f"{directory}: no demonstrations of {names}")
    return kept


def read_dir(directory: str | os.PathLike, characters: Iterable[str] | None = None) -> list[Demo]:
    """Reads every demonstration `*.mcap` of `directory`, sorted by file name.

    Args:
      directory: folder of demonstration files.
      characters: read only the files of these characters (by the `demo_path` naming).

    Raises:
      RecordingError: see `list_demos` and `read_demo`; also when a file's name and the
        character it holds disagree.
    """
    return [read_checked(p) for p in list_demos(directory, characters)]


Kind = tuple[str | None, str | None, str | None]
"""What made a demonstration: its DART noise, feedback expert and physics metadata."""


def kind_of(demo: Demo) -> Kind:
    """What made a demonstration: its "dart_noise", "feedback" and "physics" metadata (noise
    and feedback None: the expert's own execution, `calligrax.data.generate.noise_meta`;
    physics: `calligrax.world.engine.physics_meta`, None when unrecorded)."""
    return demo.extra.get("dart_noise"), demo.extra.get("feedback"), demo.extra.get("physics")


def describe_kind(kind: Kind) -> str:
    """A kind (`kind_of`) in words."""
    noise, feedback, physics = kind
    if noise is None and feedback is None:
        made = "plain (the expert's own execution)"
    else:
        digest = hashlib.sha256((feedback or "").encode()).hexdigest()[:8]
        made = f"DART noise {noise} (feedback expert {digest})"
    return f"{made}, {_describe_physics(physics)}"


def _describe_physics(physics: str | None) -> str:
    """Recorded physics in a few words."""
    if physics is None:
        return "physics unrecorded (older)"
    try:
        p = json.loads(physics)
        return (
            f"physics {1e3 * p['timestep']:g} ms x {p['substeps']}, "
            f"{p['iterations']}/{p['ls_iterations']} iterations"
        )
    except (TypeError, KeyError, ValueError):  # not the JSON physics_meta writes
        return f"physics {physics}"


def _kib(n_bytes: int) -> str:
    return f"{n_bytes / 1024:.1f} KiB" if n_bytes < 1024**2 else f"{n_bytes / 1024**2:.1f} MiB"


def check_dir(directory: str | os.PathLike, progress: bool = False) -> list[str]:
    """Checks every demonstration of `directory`; returns one line per file and a summary line.

    Args:
      directory: folder of demonstration files.
      progress: show a tqdm progress bar on stderr (only when there are more than 20 files).

    Raises:
      RecordingError: on the first bad file, naming it and the problem; or when the folder
        mixes kinds of demonstrations (`kind_of`: plain, DART of another noise or feedback).
    """
    from tqdm import tqdm  # noqa: PLC0415 (only the CLI needs it)

    files = _demo_files(directory)
    lines = []
    steps = 0
    size = 0
    chars: dict[str, int] = {}
    kinds: dict[Kind, list[str]] = {}
    for path in tqdm(
        files,
        desc="check",
        unit="file",
        disable=not progress or len(files) <= 20,
        file=sys.stderr,
        leave=False,
    ):
        demo = read_checked(path)
        n_bytes = path.stat().st_size
        steps += demo.steps
        size += n_bytes
        chars[demo.char] = chars.get(demo.char, 0) + 1
        kinds.setdefault(kind_of(demo), []).append(path.name)
        h, w = demo.image_hw
        lines.append(
            f"{path.name}  {demo.char} U+{ord(demo.char):04X}  T={demo.steps}"
            f" ({demo.steps / demo.control_hz:.2f} s at {demo.control_hz:g} Hz)"
            f"  image {h}x{w}  canvas {demo.canvas_HxW.shape[0]}x{demo.canvas_HxW.shape[1]}"
            f"  seeds {demo.style_seed}/{demo.perturbation_seed}  {_kib(n_bytes)}"
        )
    if len(kinds) > 1:
        found = "; ".join(
            f"{len(names)} {describe_kind(kind)} (e.g. {names[0]})" for kind, names in kinds.items()
        )
        raise RecordingError(
            f"{directory} mixes {len(kinds)} kinds of demonstrations: {found}; a training "
            "reads one kind: move the others to a folder of their own"
        )
    shown = "".join(list(chars)[:30]) + ("..." if len(chars) > 30 else "")
    lines.append(
        f"ok: {len(files)} files, {len(chars)} characters ({shown}), {steps} steps, {_kib(size)}"
    )
    return lines
