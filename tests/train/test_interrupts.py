"""Ctrl-C of a command exits 130 with "interrupted" whenever it comes: while the command
imports, while XLA compiles (where the interpreter's teardown used to die of SIGSEGV), and
where Python would swallow the KeyboardInterrupt (a garbage collection callback). SIGTERM
(`kill`, a batch queue) exits 143 with "terminated", after the same clean-up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from helpers import save_fake_checkpoint, tiny_policy_config
from tiny_train import tiny_config

from calligrax.train.config import config_to_dict


def _interrupt(cmd, ready, cwd, env=None, timeout=300, sig=signal.SIGINT):
    """Starts `cmd`, sends `sig` once `ready()` (polled), returns (returncode, stderr)."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # pytest run as a background job
        signal.signal(signal.SIGINT, signal.default_int_handler)  # `cmd` must not inherit it
    proc = subprocess.Popen(
        cmd, cwd=cwd, env={**os.environ, **(env or {})}, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    start = time.monotonic()
    while not ready(time.monotonic() - start) and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def test_ctrl_c_while_a_command_imports_exits_130(tmp_path):
    code, err = _interrupt(
        [sys.executable, "-m", "calligrax.train", "--help"], lambda t: t > 0.5, tmp_path
    )
    assert (code, err) == (130, "interrupted\n")


def test_sigterm_while_a_command_imports_exits_143(tmp_path):
    code, err = _interrupt([sys.executable, "-m", "calligrax.train", "--help"],
                           lambda t: t > 0.5, tmp_path, sig=signal.SIGTERM)  # fmt: skip
    assert (code, err) == (143, "terminated\n")


def test_sigterm_of_an_evaluation_leaves_no_folder_and_exits_143(tmp_path):
    save_fake_checkpoint(tmp_path / "run", tiny_policy_config(image_size=64))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "calligrax.eval", "--checkpoint", str(tmp_path / "run"),
           "--characters", "一", "--seeds", "1", "--no-video", "--no-progress", "--out",
           str(out)]  # fmt: skip
    # The folder is claimed before the rollout compiles; the signal lands during the compile.
    code, err = _interrupt(cmd, lambda t: out.exists(), tmp_path, {"CALLIGRAX_CACHE": "off"},
                           sig=signal.SIGTERM)  # fmt: skip
    assert (code, err.splitlines()[-1:]) == (143, ["terminated"]), err[-2000:]
    assert "Traceback" not in err
    assert not out.exists()


def test_a_swallowed_ctrl_c_is_raised_again(tmp_path):
    script = (
        "import gc, time\n"
        "from calligrax import _platform\n"
        "_platform.take_interrupts()\n"
        "def callback(phase, info):\n"
        "    raise KeyboardInterrupt  # as a Ctrl-C that lands in jax's gc callback\n"
        "gc.callbacks.append(callback); gc.collect(); gc.callbacks.remove(callback)\n"
        "try:\n"
        "    time.sleep(30); print('swallowed')\n"
        "except KeyboardInterrupt:\n"
        "    print('raised')\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    assert out.stdout == "raised\n" and "Exception ignored" not in out.stderr


@pytest.mark.slow
def test_ctrl_c_while_training_compiles_exits_130_and_leaves_no_folder(demos_dir, tmp_path):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(config_to_dict(tiny_config(demos_dir))))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "calligrax.train", "--config", str(config), "--out", str(out),
           "--no-progress"]  # fmt: skip
    # The folder is claimed after the data are read, just before the train step compiles.
    for ready in (lambda t: out.exists(), lambda t: out.exists() and t > 3, lambda t: t > 2):
        code, err = _interrupt(cmd, ready, tmp_path, env={"CALLIGRAX_CACHE": "off"})
        assert (code, err.splitlines()[-1:]) == (130, ["interrupted"]), err[-2000:]
        assert "Traceback" not in err
        assert not out.exists()  # a run that never got a checkpoint leaves nothing
    subprocess.run([*cmd[:-1]], cwd=tmp_path, check=True, capture_output=True)  # a rerun succeeds
    assert (out / "report.json").is_file()
