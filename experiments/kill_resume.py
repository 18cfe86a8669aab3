"""Experiment: a training killed (SIGKILL) at random points and resumed ends as if never stopped.

    python experiments/kill_resume.py [--kills 5] [--seed 0] [--out runs/kill_resume]

On a tiny model (140 steps, logs every 5, checkpoints every 7, so checkpoints fall inside log
windows) and two recorded demonstrations of 一 (generated into `<out>/demos` when missing):

1. an uninterrupted reference run;
2. the same run killed `--kills` times, each time at a random moment after a checkpoint one
   to three ahead of the newest appeared, and resumed (`--resume`) until it finishes;
3. two trainings started into one folder: the second must be refused while the first runs,
   and the first must finish with the reference's results.

It prints whether metrics.jsonl (without its wall-time field `steps_per_s`) and every array
of the final checkpoint are identical to the reference's, and exits 1 if not.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TINY = [
    "steps=140", "batch_size=4", "log_every=5", "ckpt_every=7", "eval_every=30",
    "keep_checkpoints=0", "data.characters=一", "data.per_character=2",
    "data.val_per_character=1", "data.val_windows=8", "model.image_size=64",
    "model.channels=4,8", "model.fpn_channels=4", "model.glyph_size=16",
    "model.glyph_channels=4", "model.glyph_dim=4", "model.encoder_hidden=8",
    "model.latent_dim=4", "model.lstm_hidden=8", "model.decoder_hidden=8",
]  # fmt: skip


def train(args: list[str], wait: bool = True) -> subprocess.Popen | subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "calligrax.train", "--no-progress", *args]
    if wait:
        return subprocess.run(cmd, capture_output=True, text=True, check=False)
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def records(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k != "steps_per_s"} for x in lines]


def final_arrays(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "ckpt_00000140" / "arrays.npz") as f:
        return {k: f[k] for k in f.files}


def same_run(a: Path, b: Path) -> tuple[bool, bool]:
    arrays_a, arrays_b = final_arrays(a), final_arrays(b)
    same_arrays = arrays_a.keys() == arrays_b.keys() and all(
        np.array_equal(arrays_a[k], arrays_b[k]) for k in arrays_a
    )
    return records(a) == records(b), same_arrays


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/kill_resume")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    out = Path(args.out)
    demos = out / "demos"
    if len(list(demos.glob("*.mcap"))) < 2:
        subprocess.run(
            [sys.executable, "-m", "calligrax.demos", "--characters", "一",
             "--per-character", "2", "--out", str(demos)], check=True,
        )  # fmt: skip
    common = [*TINY, f"data.demos={demos}"]

    ref = out / "reference"
    if not (ref / "ckpt_00000140").is_dir():
        done = train(["--out", str(ref), "--overwrite", *common])
        assert done.returncode == 0, done.stderr

    killed = out / "killed"
    proc = train(["--out", str(killed), "--overwrite", *common], wait=False)
    for k in range(args.kills):
        # A checkpoint a few ahead of the newest, then a random moment after it (between
        # checkpoints, with steps done since the checkpoint that the resume must redo).
        newest = max([int(p.name[5:]) for p in killed.glob("ckpt_*")] or [0])
        target = min(newest + 7 * rng.randint(1, 3), 133)
        while not (killed / f"ckpt_{target:08d}").is_dir() and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is not None:
            print(f"kill {k + 1}: the run had already finished")
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        steps = sorted(p.name for p in killed.glob("ckpt_*"))
        logged = [
            int(m.group(1))
            for m in re.finditer(r'"step": (\d+)', (killed / "metrics.jsonl").read_text())
        ]
        print(f"kill {k + 1}: SIGKILL with {steps[-1]} the newest checkpoint and step "
              f"{max(logged, default=0)} the last logged", flush=True)  # fmt: skip
        proc = train(["--resume", str(killed)], wait=False)
    proc.wait()
    if proc.returncode != 0:
        print(proc.stderr.read())
        return 1
    same_metrics, same_arrays = same_run(ref, killed)
    print(f"killed {args.kills} times and resumed: metrics.jsonl identical: {same_metrics}; "
          f"final arrays identical: {same_arrays}")  # fmt: skip

    shared = out / "shared"
    first = train(["--out", str(shared), "--overwrite", *common], wait=False)
    while not (shared / ".lock").exists() and first.poll() is None:
        time.sleep(0.05)
    second = train(["--out", str(shared), *common, "seed=1"])
    first.wait()
    refused = second.returncode == 1 and second.stderr.count("\n") == 1
    print(f"second training into one folder: rc {second.returncode}: {second.stderr.strip()}")
    intact = first.returncode == 0 and all(same_run(ref, shared))
    print(f"the first finished intact (identical to the reference): {intact}")
    return 0 if same_metrics and same_arrays and refused and intact else 1


if __name__ == "__main__":
    sys.exit(main())
