"""Output folders and files: nothing replaced that is not calligrax's, one writer at a time,
unwritable places refused before any work, files written with the user's umask."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import pytest

from calligrax import io
from calligrax.errors import ConfigError


def _victim(path):
    path.mkdir()
    (path / "notes.txt").write_text("mine")
    (path / "sub").mkdir()
    (path / "sub" / "a.mcap").write_bytes(b"x")
    return path


def test_overwrite_replaces_only_a_marked_folder_of_the_same_kind(tmp_path):
    victim = _victim(tmp_path / "victim")
    with pytest.raises(ConfigError, match="not empty: hint"):
        io.check_output_dir(victim, "run folder", "run", "hint")
    with pytest.raises(ConfigError, match="is not a calligrax run folder .* no .calligrax marker"):
        io.claim_dir(victim, "run folder", "run", "hint", overwrite=True)
    assert (victim / "notes.txt").read_text() == "mine" and (victim / "sub" / "a.mcap").exists()
    run = tmp_path / "run"
    io.claim_dir(run, "run folder", "run", "hint").release()
    (run / "config.json").write_text("{}")
    with pytest.raises(ConfigError, match="not a calligrax eval folder"):
        io.claim_dir(run, "--out", "eval", "hint", overwrite=True)
    lock = io.claim_dir(run, "run folder", "run", "hint", overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == sorted([io.LOCK, io.MARKER])
    assert json.loads((run / io.MARKER).read_text())["kind"] == "run"
    assert lock.replaced == tmp_path / f".run.old-{os.getpid()}"
    (run / "new.txt").write_text("new")
    lock.release()  # before anything was worth keeping: the old folder comes back
    assert sorted(p.name for p in run.iterdir()) == sorted([io.MARKER, "config.json"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "victim"]
    lock = io.claim_dir(run, "run folder", "run", "hint", overwrite=True)
    lock.discard_replaced()
    lock.release()
    assert sorted(p.name for p in run.iterdir()) == [io.MARKER]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "victim"]


def test_a_claim_stopped_inside_leaves_no_new_folder_and_puts_the_old_one_back(
    tmp_path, monkeypatch
):
    def stop(*args, **kwargs):
        raise KeyboardInterrupt  # Ctrl-C while the marker is written

    run = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(io, "write_text_atomic", stop)
        with pytest.raises(KeyboardInterrupt):
            io.claim_dir(run, "run folder", "run", "hint")
    assert not run.exists()
    io.claim_dir(run, "run folder", "run", "hint").release()
    (run / "config.json").write_text("{}")
    with monkeypatch.context() as m:
        m.setattr(io, "write_text_atomic", stop)
        with pytest.raises(KeyboardInterrupt):
            io.claim_dir(run, "run folder", "run", "hint", overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == sorted([io.MARKER, "config.json"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    # A folder another writer holds is refused and left as it is.
    other = tmp_path / "other"
    held = io.claim_dir(other, "run folder", "run", "hint")
    try:
        with pytest.raises(ConfigError, match="is being written by process"):
            io.claim_dir(other, "run folder", "run", "hint")
        assert (other / io.LOCK).is_file() and (other / io.MARKER).is_file()
    finally:
        held.release()


def test_an_abandoned_claim_leaves_what_was_there_before(tmp_path):
    made = tmp_path / "deep" / "made"
    lock = io.claim_dir(made, "--out", "eval", "hint")
    (made / "canvas.png").write_bytes(b"x")
    lock.abandon()
    assert not made.exists() and not lock.held
    lock.release()  # idempotent
    empty = tmp_path / "empty"
    empty.mkdir()  # the user's own empty folder: kept, emptied
    lock = io.claim_dir(empty, "--out", "eval", "hint")
    (empty / "sub").mkdir()
    (empty / "sub" / "a.png").write_bytes(b"x")
    lock.abandon()
    assert empty.is_dir() and not any(empty.iterdir())
    old = tmp_path / "old"  # replaced with --overwrite: put back as it was
    io.claim_dir(old, "--out", "eval", "hint").release()
    (old / "report.json").write_text("{}")
    lock = io.claim_dir(old, "--out", "eval", "hint", overwrite=True)
    (old / "part.png").write_bytes(b"x")
    lock.abandon()
    assert sorted(p.name for p in old.iterdir()) == sorted([io.MARKER, "report.json"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep", "empty", "old"]


def test_a_folder_left_aside_by_a_killed_process_is_reported(tmp_path, capsys):
    run = tmp_path / "run"
    io.claim_dir(run, "run folder", "run", "hint").release()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    aside = tmp_path / f".run.old-{int(dead.stdout)}"
    aside.mkdir()
    io.claim_dir(run, "run folder", "run", "hint", overwrite=True).release()
    assert f"{aside} holds the folder that process {int(dead.stdout)} replaced" in (
        capsys.readouterr().err
    )
    assert aside.is_dir()  # never deleted by calligrax


def test_the_working_directory_is_never_replaced(tmp_path, monkeypatch):
    here = tmp_path / "here"
    io.claim_dir(here, "run folder", "run", "hint").release()
    (here / "sub").mkdir()
    (here / "sub" / "file.txt").write_text("keep")
    monkeypatch.chdir(here / "sub")
    for target in (".", ".."):
        with pytest.raises(ConfigError, match="holds the working directory"):
            io.claim_dir(target, "run folder", "run", "hint", overwrite=True)
    assert (here / "sub" / "file.txt").read_text() == "keep"


def test_a_file_is_not_a_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        io.check_output_dir(tmp_path / "f", "--out", "eval", "hint")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        io.check_writable_dir(tmp_path / "f", "--out")


def test_one_writer_at_a_time_and_stale_locks_are_taken_over(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    with io.FolderLock(folder, "run folder"):
        with pytest.raises(ConfigError, match=rf"being written by process {os.getpid()} on "):
            io.FolderLock(folder, "run folder").acquire()
    # A lock left by a process that has exited (SIGKILL) is reported and replaced.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    holder = {"pid": int(dead.stdout), "host": os.uname().nodename, "since": "then"}
    (folder / io.LOCK).write_text(json.dumps(holder))
    with io.FolderLock(folder, "run folder"):
        assert json.loads((folder / io.LOCK).read_text())["pid"] == os.getpid()
    assert f"removing the stale lock of process {holder['pid']}" in capsys.readouterr().err
    # A lock that names no process is refused in one line, never taken over.
    for pid in ('"abc"', "null", "-3", "true"):
        (folder / io.LOCK).write_text(f'{{"pid": {pid}, "host": "h", "since": "then"}}')
        with pytest.raises(ConfigError, match=r"names no process \(pid .*delete the lock"):
            io.FolderLock(folder, "run folder").acquire()
    (folder / io.LOCK).write_text("")  # cut between its creation and its write
    with pytest.raises(ConfigError, match=r"names no process \(pid None"):
        io.FolderLock(folder, "run folder").acquire()
    # A live holder on another host is never taken over.
    (folder / io.LOCK).write_text(json.dumps({**holder, "host": "elsewhere"}))
    with pytest.raises(ConfigError, match="on elsewhere since then"):
        io.FolderLock(folder, "run folder").acquire()


def test_output_files_are_checked_before_the_work(tmp_path):
    with pytest.raises(ConfigError, match=r"x.jpg: expected a .png file name"):
        io.check_output_file(tmp_path / "x.jpg", "--out", ".png")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ConfigError, match="dir.png is a folder"):
        io.check_output_file(tmp_path / "dir.png", "--out", ".png")
    assert io.check_output_file(tmp_path / "new" / "x.png", "--out", ".png").parent.is_dir()
    assert not list((tmp_path / "new").iterdir())  # the probe leaves nothing


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_unwritable_places_are_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match="cannot be written|is not writable"):
            io.check_output_file(ro / "x.png", "--out", ".png")
        with pytest.raises(ConfigError, match="is not writable"):
            io.check_output_dir(ro / "run", "run folder", "run", "hint")
    finally:
        ro.chmod(0o755)


def test_atomic_files_follow_the_umask(tmp_path):
    path = io.write_text_atomic(tmp_path / "a.json", "{}")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io.UMASK
