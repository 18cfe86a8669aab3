"""What fails, from the episodes: each failed episode's mode, per character and condition.

    python experiments/failures.py EVAL [EVAL ...] [--out runs/failures] [--tiles 8]

Each EVAL is an evaluation folder (`calligrax.eval`'s report.json and canvases/). A failed
episode (not completed) gets the first mode of `MODES` that fits it:
- "never pressed": no ink and no pressed step;
- "no ink": pressed steps, but no ink (the pen pressed in the air);
- "stopped early": the uncovered strokes are the last ones (every stroke before the first
  uncovered one covered, none after it);
- "stroke skipped": an uncovered stroke with a covered one after it;
- "stray ink": every stroke covered, but more stray ink than completion allows.
Writes `<out>/FAILURES.md` (per character and condition: failed of all, the count of each
mode, the mean covered strokes of the failures) and, per character with failures,
`<out>/failures_<codepoint>.png`: up to `--tiles` failed writing boxes a condition, captioned
with the evaluation, seed and mode.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from calligrax import io
from calligrax.eval.config import CONDITIONS
from calligrax.task import metrics
from calligrax.viz import figures

MODES = ("never pressed", "no ink", "stopped early", "stroke skipped", "stray ink")
SHORT = {"never pressed": "none", "no ink": "air", "stopped early": "stop", "stroke skipped": "skip",
         "stray ink": "stray"}  # fmt: skip


def mode(episode: dict, cfg: metrics.ScoreConfig = metrics.ScoreConfig()) -> str:
    """The failure mode of a failed episode (see the module docstring)."""
    covered = [c >= cfg.stroke_coverage for c in episode["stroke_coverage"]]
    if episode["ink_fraction"] == 0:
        return "no ink" if episode["pen_down_steps"] else "never pressed"
    if all(covered):
        return "stray ink"
    first = covered.index(False)
    return "stopped early" if not any(covered[first:]) else "stroke skipped"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("evals", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("runs/failures"))
    parser.add_argument("--tiles", type=int, default=8, help="failed boxes a condition shown")
    args = parser.parse_args()
    reports = []
    for folder in args.evals:
        path = folder / "report.json"
        if not path.is_file():
            raise SystemExit(f"error: {path} is missing: pass calligrax.eval output folders")
        reports.append((folder, json.loads(path.read_text())))
    chars = reports[0][1]["characters"]
    lines = [
        "# What fails",
        "",
        f"Evaluations: {', '.join(str(f) for f, _ in reports)}. Failed episodes of all, each "
        "failure's mode (experiments/failures.py), and the mean strokes the failures covered.",
        "",
        "| character | condition | failed | " + " | ".join(MODES) + " | strokes covered |",
        "| --- | --- | ---: |" + " ---: |" * len(MODES) + " ---: |",
    ]
    numbers: dict = {}
    for char in chars:
        rows, any_failed = [], False
        for cond in CONDITIONS:
            failed, total = [], 0
            for folder, rep in reports:
                eps = rep["per_character"][char][cond]["episodes"]
                total += len(eps)
                failed += [(folder, e, mode(e)) for e in eps if not e["completion"]]
            counts = collections.Counter(m for _, _, m in failed)
            strokes = rep["per_character"][char]["strokes"]
            mean_cov = np.mean([e["strokes_covered"] for _, e, _ in failed]) if failed else 0
            numbers.setdefault(char, {})[cond] = {
                "failed": len(failed), "episodes": total, **{m: counts[m] for m in MODES},
            }  # fmt: skip
            cov = f"{mean_cov:.1f} of {strokes}" if failed else ""
            lines.append(f"| {char} | {cond} | {len(failed)}/{total} | "
                         + " | ".join(str(counts[m]) for m in MODES) + f" | {cov} |")  # fmt: skip
            if failed:
                any_failed = True
                tiles, labels = [], []
                for folder, e, m in failed[: args.tiles]:
                    img = cv2.imread(str(folder / e["canvas"]), cv2.IMREAD_GRAYSCALE)
                    if img is None:
                        continue
                    tiles.append(figures.resize(img, 128))
                    labels.append(f"{folder.parent.name} s{e['seed']} {SHORT[m]}")
                if tiles:
                    row = figures.grid(tiles, args.tiles, labels)
                    rows.append(figures.caption(row, f"{cond}: {len(failed)}/{total} failed"))
        if any_failed and rows:
            cp = f"{ord(char):05x}"
            figures.save_png(args.out / f"failures_{cp}.png", figures.vstack(rows, pad=6))
    io.write_text_atomic(args.out / "FAILURES.md", "\n".join(lines) + "\n")
    io.write_json(args.out / "failures.json", numbers)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
