"""Ctrl-C at 2, 5, 10, 15, 20 and 30 s into `train --steps 40`, `eval --seeds 1` and `write`:
each must exit 130 with "interrupted", and a later `--resume` or rerun must succeed.

    python experiments/interrupts.py --demos DIR --char 一 --out runs/interrupts

DIR holds at least two demonstrations of the character. The compilation cache is off
(`CALLIGRAX_CACHE=off`), so the interrupts land while XLA compiles, where they used to end in
SIGSEGV.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

DELAYS_S = (2, 5, 10, 15, 20, 30)


def interrupt(cmd: list[str], delay_s: float, env: dict) -> tuple[int, str, float]:
    """(return code, last stderr line, seconds) of `cmd` sent SIGINT after `delay_s`."""
    start = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    last = (err.strip().splitlines() or [""])[-1]
    return proc.returncode, last, time.monotonic() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", required=True)
    parser.add_argument("--char", default="一")
    parser.add_argument("--out", default="runs/interrupts")
    args = parser.parse_args()
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        # A background job's shell ignores SIGINT and its children would inherit that: the
        # commands get it as a terminal's Ctrl-C delivers it.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    env = {**os.environ, "CALLIGRAX_CACHE": "off"}
    py = [sys.executable, "-m"]
    data = [f"data.demos={args.demos}", f"data.characters={args.char}", "data.per_character=2",
            "data.val_per_character=1", "ckpt_every=10"]  # fmt: skip
    base = out / "base"
    subprocess.run([*py, "calligrax.train", "--steps", "40", "--out", str(base), "--no-progress",
                    *data], env=env, check=True, capture_output=True)  # fmt: skip
    commands = {
        "train": lambda k: [*py, "calligrax.train", "--steps", "40", "--out", str(out / f"t{k}"),
                            "--no-progress", *data],
        "eval": lambda k: [*py, "calligrax.eval", "--checkpoint", str(base), "--seeds", "1",
                           "--characters", args.char, "--out", str(out / f"e{k}"), "--no-video"],
        "write": lambda k: [*py, "calligrax.write", args.char, "--checkpoint", str(base), "--out",
                            str(out / f"w{k}.png"), "--no-progress"],
    }  # fmt: skip
    good = total = 0
    for name, command in commands.items():
        for k, delay in enumerate(DELAYS_S):
            code, last, took = interrupt(command(k), delay, env)
            ok = code == 130 and last == "interrupted"
            good += ok
            total += 1
            print(f"{name} Ctrl-C at {delay:2d} s: exit {code} after {took:.1f} s, {last!r}",
                  flush=True)  # fmt: skip
        # A later run: the train folder interrupted last resumes (or starts again), the others rerun.
        last = command(len(DELAYS_S) - 1)
        folder = out / f"t{len(DELAYS_S) - 1}"
        if name == "train" and any(folder.glob("ckpt_*")):
            last = [*py, "calligrax.train", "--resume", str(folder), "--no-progress"]
        rerun = subprocess.run(last, env=env, capture_output=True, text=True, check=False)
        print(f"{name} afterwards: {' '.join(last[2:4])} ... exit {rerun.returncode}", flush=True)
    print(f"exit 130 with 'interrupted': {good} of {total}")
    return 0 if good == total else 1


if __name__ == "__main__":
    sys.exit(main())
