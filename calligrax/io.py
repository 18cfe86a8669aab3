"""Atomic writes, JSON and run folders: nothing is left half-written."""

from __future__ import annotations

import datetime
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from calligrax.errors import ConfigError


def write_atomic(path: str | os.PathLike, write, fsync: bool = False) -> Path:
    """Writes a file through `write(binary_file)` into a temp file beside it, then renames it.

    Readers see the old file or the whole new one, never a half-written one; on any failure
    the temp file is removed and the target is untouched. `fsync` flushes to disk first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """`write_atomic` of a UTF-8 text (reports, configs, JSON)."""
    return write_atomic(path, lambda f: f.write(text.encode("utf-8")))


RUNS_DIR = Path("runs")
"""Where training runs, and evaluations of the expert, go by default."""


def timestamp() -> str:
    """Local time as `YYYYmmdd-HHMMSS`, for default folder names."""
    return datetime.datetime.now().strftime("%Y%m%d-%H%M%S")


def write_json(path: str | os.PathLike, obj: Any, allow_nan: bool = False) -> Path:
    """`obj` as indented UTF-8 JSON, written atomically (NaN refused unless `allow_nan`)."""
    text = json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=allow_nan) + "\n"
    return write_text_atomic(path, text)


def prepare_dir(path: str | os.PathLike, label: str, hint: str, overwrite: bool = False) -> Path:
    """Creates an output folder; refuses a file, or a non-empty folder unless `overwrite`.

    Args:
      path: the folder.
      label: how messages name it ("run folder", "--out").
      hint: what to do instead, appended to the refusal of a non-empty folder.
      overwrite: empty a non-empty folder instead of refusing it.

    Raises:
      ConfigError: `path` is a file, or a non-empty folder without `overwrite`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{label} {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise ConfigError(f"{label} {path} exists and is not empty: {hint}")
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    return path
