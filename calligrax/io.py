"""Atomic writes, JSON and run folders: nothing is left half-written."""

from __future__ import annotations

import datetime
import json
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from typing import Any

import calligrax
from calligrax.errors import ConfigError

_UMASK = os.umask(0)
os.umask(_UMASK)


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
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it private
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


MARKER = ".calligrax"
"""The file that marks a folder as calligrax's own output (JSON: kind, version)."""
LOCK = ".lock"
"""The file that marks a folder as being written by a live process (JSON: pid, host, since)."""
_OURS = (MARKER, LOCK)


def _marker_kind(path: Path) -> str | None:
    try:
        return json.loads((path / MARKER).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


def _has_content(path: Path) -> bool:
    return path.is_dir() and any(p.name not in _OURS for p in path.iterdir())


def check_output_dir(
    path: str | os.PathLike, label: str, kind: str, hint: str, overwrite: bool = False
) -> Path:
    """Checks, changing nothing, that `path` may become a `kind` output folder.

    A folder that holds anything is refused unless `overwrite`, and even then unless it is a
    calligrax `kind` folder (its `MARKER` says so) that does not hold the working directory.

    Raises:
      ConfigError: naming the folder and what to do instead.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{label} {path} exists and is not a folder")
    if _has_content(path):
        if not overwrite:
            raise ConfigError(f"{label} {path} exists and is not empty: {hint}")
        here = Path.cwd().resolve()
        if path.resolve() == here or path.resolve() in here.parents:
            raise ConfigError(f"{label} {path} holds the working directory: it is never replaced")
        if _marker_kind(path) != kind:
            raise ConfigError(
                f"{label} {path} is not a calligrax {kind} folder (it has no {MARKER} marker): "
                "--overwrite replaces only those; choose another folder"
            )
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{label} {path}: {parent} is not writable")
    return path


def claim_dir(
    path: str | os.PathLike, label: str, kind: str, hint: str, overwrite: bool = False
) -> FolderLock:
    """Makes `path` this process's `kind` output folder and returns its held `FolderLock`.

    `check_output_dir` first; then the folder is created and locked, and only under the lock
    is it emptied (with `overwrite`) and marked. Release the lock (`with` or `release`) when
    the writing is done.

    Raises:
      ConfigError: as `check_output_dir`, another process holds the folder, or it cannot be
        written.
    """
    path = check_output_dir(path, label, kind, hint, overwrite)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{label} {path} cannot be created: {err.strerror or err}") from None
    lock = FolderLock(path, label).acquire()
    try:
        check_output_dir(path, label, kind, hint, overwrite)  # again, now that it is ours
        for child in path.iterdir():
            if child.name != LOCK:
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        marker = {"kind": kind, "calligrax_version": calligrax.__version__}
        write_text_atomic(path / MARKER, json.dumps(marker) + "\n")
    except OSError as err:
        lock.release()
        raise ConfigError(f"{label} {path} cannot be written: {err.strerror or err}") from None
    except BaseException:
        lock.release()
        raise
    return lock


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FolderLock:
    """One writer at a time: `with FolderLock(path, label): ...` holds `path/.lock`.

    A lock whose process is gone (same host, pid not running) is reported and taken over; a
    live one is refused with a one-line `ConfigError` naming its holder.
    """

    def __init__(self, path: str | os.PathLike, label: str):
        self.file = Path(path) / LOCK
        self.label = label
        self.held = False

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> FolderLock:
        """Takes the lock (see the class docstring)."""
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": timestamp()}
        for _ in range(2):
            try:
                fd = os.open(self.file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder.get("host") == me["host"] and not _alive(int(holder.get("pid", -1))):
                    print(
                        f"{self.label} {self.file.parent}: removing the stale lock of process "
                        f"{holder.get('pid')} (started {holder.get('since')}, no longer running)",
                        file=sys.stderr,
                    )
                    self.file.unlink(missing_ok=True)
                    continue
                raise ConfigError(
                    f"{self.label} {self.file.parent} is being written by process "
                    f"{holder.get('pid')} on {holder.get('host')} since {holder.get('since')}: "
                    "wait for it to finish, or choose another folder"
                ) from None
            except OSError as err:
                raise ConfigError(
                    f"{self.label} {self.file.parent} cannot be written: {err.strerror or err}"
                ) from None
            with os.fdopen(fd, "w") as f:
                f.write(json.dumps(me) + "\n")
            self.held = True
            return self
        raise ConfigError(f"{self.label} {self.file.parent}: could not take its lock")

    def _holder(self) -> dict:
        try:
            holder = json.loads(self.file.read_text())
            return holder if isinstance(holder, dict) else {}
        except (OSError, ValueError):
            return {}

    def release(self) -> None:
        """Gives the lock back (idempotent)."""
        if self.held:
            self.file.unlink(missing_ok=True)
            self.held = False


def check_output_file(path: str | os.PathLike, label: str, suffix: str) -> Path:
    """Checks, before any work, that a `suffix` file can be written at `path`.

    Raises:
      ConfigError: another file type, a folder, or a folder that cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() != suffix:
        raise ConfigError(f"{label} {path}: expected a {suffix} file name")
    if path.is_dir():
        raise ConfigError(f"{label} {path} is a folder: give a {suffix} file name")
    _probe(path.parent, label, path)
    return path


def check_writable_dir(path: str | os.PathLike, label: str) -> Path:
    """Creates the folder `path` if needed and checks that files can be written in it.

    Raises:
      ConfigError: `path` is a file, or cannot be created or written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{label} {path} exists and is not a folder")
    _probe(path, label, path)
    return path


def _probe(folder: Path, label: str, path: Path) -> None:
    """Creates `folder` if needed and writes (and removes) a file there; ConfigError if not."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ConfigError(f"{label} {path} cannot be written: {err.strerror or err}") from None
