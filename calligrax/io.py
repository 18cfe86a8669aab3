"""Atomic writes, JSON and run folders: nothing is left half-written."""

from __future__ import annotations

import datetime
import glob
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

UMASK = os.umask(0)
os.umask(UMASK)
"""The process's umask (files made private by mkstemp get the user's usual mode back)."""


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
        os.chmod(tmp, 0o666 & ~UMASK)  # mkstemp makes it private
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

    `check_output_dir` first; then the folder is created and locked, and marked. With
    `overwrite`, a folder that holds something is first locked, then moved aside whole to the
    hidden sibling `.<name>.old-<pid>` (`FolderLock.replaced`): `FolderLock.discard_replaced`
    deletes it once the new output is worth keeping, and `release` before that puts it back
    as it was. Release the lock (`with` or `release`) when the writing is done.

    Raises:
      ConfigError: as `check_output_dir`, another process holds the folder, or it cannot be
        written.
    """
    path = check_output_dir(path, label, kind, hint, overwrite)
    _note_replaced(path, label)
    aside = None
    if overwrite and _has_content(path):
        aside = _move_aside(path, label, kind, hint)
    created = not path.exists()  # then a failure or Ctrl-C before the return removes it
    lock = None
    try:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"{label} {path} cannot be created: {err.strerror or err}") from None
        try:
            lock = FolderLock(path, label).acquire()
        except ConfigError:
            created = False  # another writer's folder (its lock refused us): left to it
            raise
        lock.replaced = aside
        try:
            check_output_dir(path, label, kind, hint)  # again, now that it is ours: still empty
            marker = {"kind": kind, "calligrax_version": calligrax.__version__}
            write_text_atomic(path / MARKER, json.dumps(marker) + "\n")
        except OSError as err:
            raise ConfigError(f"{label} {path} cannot be written: {err.strerror or err}") from None
    except BaseException:
        if lock is not None:
            lock.replaced = None  # put back below, once the new folder is gone
            lock.release()
        if created:
            shutil.rmtree(path, ignore_errors=True)
        _put_back(aside, path, label)
        raise
    lock.created = created
    return lock


_ASIDE = ".{name}.old-{pid}"
"""The sibling a replaced output folder waits in until its replacement is worth keeping."""


def _move_aside(path: Path, label: str, kind: str, hint: str) -> Path:
    """Locks the folder `path` (no other writer), checks it again and renames it to a free
    `_ASIDE` sibling, without the lock; returns that sibling."""
    old = FolderLock(path, label).acquire()
    try:
        check_output_dir(path, label, kind, hint, overwrite=True)
        aside = path.parent / _ASIDE.format(name=path.name, pid=os.getpid())
        n = 1
        while aside.exists():
            aside = path.parent / (_ASIDE.format(name=path.name, pid=os.getpid()) + f".{n}")
            n += 1
        os.rename(path, aside)
    except OSError as err:
        old.release()
        raise ConfigError(f"{label} {path} cannot be moved aside: {err.strerror or err}") from None
    except BaseException:
        old.release()
        raise
    (aside / LOCK).unlink(missing_ok=True)  # our own lock, moved with the folder
    old.held = False
    return aside


def _put_back(aside: Path | None, path: Path, label: str) -> None:
    """Renames the folder moved aside back to `path` (which must be gone or empty)."""
    if aside is None:
        return
    try:
        if path.exists():
            path.rmdir()
        os.rename(aside, path)
    except OSError as err:
        print(
            f"{label} {path}: could not put the replaced folder back ({err.strerror or err}); "
            f"it is kept in {aside}",
            file=sys.stderr,
        )


def _note_replaced(path: Path, label: str) -> None:
    """Says where a folder moved aside by a process that is gone (killed) still waits."""
    for aside in path.parent.glob(_ASIDE.format(name=glob.escape(path.name), pid="*")):
        pid = aside.name.rsplit("-", 1)[-1].split(".")[0]
        if aside.is_dir() and pid.isdigit() and not _alive(int(pid)):
            print(
                f"{label} {path}: {aside} holds the folder that process {pid} replaced "
                "before it was stopped: move it back, or delete it",
                file=sys.stderr,
            )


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
        self.replaced: Path | None = None
        """The folder `claim_dir --overwrite` moved aside, until discarded or put back."""
        self.created = False
        """`claim_dir` made the folder (`abandon` removes it)."""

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
                if not self.file.exists():  # its holder released it meanwhile
                    continue
                pid = holder.get("pid")
                if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
                    raise ConfigError(
                        f"{self.label} {self.file.parent}: its lock {self.file} names no process "
                        f"(pid {pid!r}; the file is damaged, or was cut while being written): if "
                        "no calligrax process writes this folder, delete the lock and try again"
                    ) from None
                if holder.get("host") == me["host"] and not _alive(pid):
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

    def discard_replaced(self) -> None:
        """Deletes the folder moved aside (`replaced`): its replacement is worth keeping."""
        if self.replaced is not None:
            shutil.rmtree(self.replaced)
            self.replaced = None

    def abandon(self) -> None:
        """Undoes a `claim_dir` whose output will not be complete (a failure, Ctrl-C): a
        folder it created is removed, one that was there before is emptied, and the lock is
        released (which puts a folder moved aside back)."""
        folder = self.file.parent
        if self.held and self.replaced is None:
            if self.created:
                shutil.rmtree(folder, ignore_errors=True)
                self.held = False
            else:
                self._empty()
        self.release()

    def _empty(self) -> None:
        """Deletes everything in the folder but the lock."""
        folder = self.file.parent
        for child in folder.iterdir() if folder.is_dir() else ():
            if child.name == LOCK:
                continue
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()

    def release(self) -> None:
        """Gives the lock back (idempotent); a folder still moved aside (`replaced`) is put
        back in place of what was written since, as it was."""
        if self.replaced is not None:
            folder = self.file.parent
            self._empty()
            self.file.unlink(missing_ok=True)
            self.held = False
            _put_back(self.replaced, folder, self.label)
            self.replaced = None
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
