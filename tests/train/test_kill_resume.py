"""A training killed (SIGKILL) at random moments and resumed each time ends as if never
stopped; a second training into the folder of a running one is refused in one line.

Both through the `python -m calligrax.train` command, on the tiny config and the fake
demonstrations, checkpointing every 7 steps and logging every 5, so that checkpoints fall
inside log windows and each kill leaves steps done since the newest checkpoint to redo.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from tiny_train import tiny_config

from calligrax import io
from calligrax.train import checkpoint
from calligrax.train.config import config_to_dict

STEPS, CKPT_EVERY = 63, 7
KILLS = 3


def _train(args, cwd, wait=True):
    cmd = [sys.executable, "-m", "calligrax.train", "--no-progress", *args]
    if wait:
        return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _records(run_dir):
    """metrics.jsonl without its wall-time field."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k != "steps_per_s"} for line in lines]


def _arrays(run_dir):
    """Every array of the final checkpoint."""
    with np.load(checkpoint.checkpoint_dir(run_dir, STEPS) / checkpoint.ARRAYS_FILE) as f:
        return {k: f[k] for k in f.files}


def _assert_same_run(a, b):
    assert _records(a) == _records(b)
    arrays_a, arrays_b = _arrays(a), _arrays(b)
    assert arrays_a.keys() == arrays_b.keys()
    for k in arrays_a:
        np.testing.assert_array_equal(arrays_a[k], arrays_b[k], err_msg=k)


@pytest.mark.slow
def test_a_run_killed_and_resumed_ends_bit_identical_and_a_second_writer_is_refused(
    demos_dir, tmp_path
):
    config = tmp_path / "tiny.json"
    cfg = config_to_dict(tiny_config(demos_dir))
    cfg.update(steps=STEPS, log_every=5, ckpt_every=CKPT_EVERY, eval_every=30)
    config.write_text(json.dumps(cfg))
    common = ["--config", str(config)]
    reference = tmp_path / "reference"
    done = _train([*common, "--out", str(reference)], tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]

    rng = random.Random(0)
    killed = tmp_path / "killed"
    proc = _train([*common, "--out", str(killed)], tmp_path, wait=False)
    kills = 0
    for _ in range(KILLS):
        # A checkpoint one to three ahead of the newest, then a random moment after it: the
        # steps done since that checkpoint are the resume's to redo.
        newest = max([int(p.name[5:]) for p in checkpoint.list_checkpoints(killed)] or [0])
        target = min(newest + CKPT_EVERY * rng.randint(1, 3), STEPS - CKPT_EVERY)
        while not checkpoint.checkpoint_dir(killed, target).is_dir() and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is not None:  # finished before this kill
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        proc = _train(["--resume", str(killed)], tmp_path, wait=False)  # takes the stale lock
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-2000:]
    assert kills >= 1  # (3 of 3 on the 2-core CPU)
    _assert_same_run(reference, killed)

    shared = tmp_path / "shared"
    first = _train([*common, "--out", str(shared)], tmp_path, wait=False)
    while not (shared / io.LOCK).exists() and first.poll() is None:
        time.sleep(0.05)
    # Even with --overwrite, the second may not take the folder of a run in progress.
    second = _train([*common, "--out", str(shared), "--overwrite", "seed=1"], tmp_path)
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err[-2000:]
    assert second.returncode == 1 and second.stderr.count("\n") == 1, second.stderr[-2000:]
    assert f"run folder {shared} is being written by process" in second.stderr
    _assert_same_run(reference, shared)  # the first finished as if alone
