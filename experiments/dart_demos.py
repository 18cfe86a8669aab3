"""DART's demonstrations against the expert's own: how long, how much pressed, how well written.

    python experiments/dart_demos.py [--dart data/demos_dart] [--plain data/demos]

Pairs each DART demonstration with the plain one of the same character and index (the same
plan: one style seed), and prints per character the median and largest length ratio (DART's
steps over the plan's), the pressed steps (compression over `--pressed` mm) as a fraction of
the plain demonstration's, and the DART canvases' strokes covered, completions and median
stray ink (`task.metrics.score_canvas`, against KanjiVG's nominal glyph: a demonstration's
style moves its strokes, so plain ones stray too), against the plain ones'. Writes
the same numbers per demonstration to `--out` (JSON) when given. Two columns measure the
execution itself: the largest step of the pressed tip (median over the demonstrations, DART
and plain) and the largest angle between the measured orientation and the command sent from
it (median, DART and plain).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.data import demo as data_demo
from calligrax.data import folders
from calligrax.errors import CalligraxError
from calligrax.task import glyphs, metrics


def compare(
    dart: data_demo.Demo, plain: data_demo.Demo, glyph: glyphs.Glyph, pressed_m: float
) -> dict:
    """One pair's numbers: length ratio, pressed fraction, and for each demonstration its
    canvas's completion and stray ink and its execution's largest pressed step and turn."""
    out = {"char": dart.char, "length_ratio": dart.steps / plain.steps}
    pressed = [int((d.compression_T > pressed_m).sum()) for d in (dart, plain)]
    out["pressed_fraction"] = pressed[0] / max(pressed[1], 1)
    for name, d in (("dart", dart), ("plain", plain)):
        out[f"{name}_jump_mm"], out[f"{name}_turn_deg"] = execution(d, pressed_m)
        _, size = data_demo.writing_box(d)
        score = metrics.score_canvas(d.canvas_HxW, glyph, size)
        out[name] = {k: score[k] for k in ("completion", "strokes_covered", "stray_fraction")}
    return out


def execution(demo: data_demo.Demo, pressed_m: float) -> tuple[float, float]:
    """(largest step of the pressed tip, mm; largest angle between the measured orientation
    and the command sent from it, degrees)."""
    tip = demo.pose_Tx7[:, :3].astype(np.float64)
    step = np.linalg.norm(np.diff(tip, axis=0), axis=1)
    pressed = demo.compression_T[1:] > pressed_m
    jump = float(step[pressed].max()) * 1e3 if pressed.any() else 0.0
    command = data_demo.expert_command(demo)  # row k: sent from the state of row k - 1
    dot = np.abs(np.sum(demo.pose_Tx7[:-1, 3:].astype(np.float64) * command[1:, 3:], axis=1))
    turn = float(np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0))).max())
    return jump, turn


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dart", default="data/demos_dart")
    parser.add_argument("--plain", default="data/demos")
    parser.add_argument("--pressed", type=float, default=0.2, help="compression, mm")
    parser.add_argument("--out", default=None, help="JSON of every pair")
    args = parser.parse_args()
    try:
        plain = {p.name: p for p in folders.list_demos(args.plain)}
        pairs = [(p, plain.get(p.name)) for p in folders.list_demos(args.dart)]
        missing = [p.name for p, q in pairs if q is None]
        if missing:
            raise CalligraxError(
                f"{args.plain} lacks {', '.join(missing[:3])}: pair each DART file"
            )
        rows, glyph_of = [], {}
        for p, q in pairs:
            dart, plain_demo = folders.read_checked(p), folders.read_checked(q)
            if dart.char not in glyph_of:
                glyph_of[dart.char] = glyphs.load_glyph(dart.char)
            rows.append(compare(dart, plain_demo, glyph_of[dart.char], args.pressed * 1e-3))
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print("| character | demos | length ratio, median / max | pressed fraction, median / min |"
          " strokes covered, DART / plain | complete, DART / plain | stray, DART / plain (median) |"
          " largest pressed step, mm, DART / plain (median) |"
          " largest turn to the command, deg, DART / plain (median) |")  # fmt: skip
    print("| --- | ---: | --- | --- | --- | --- | --- | --- | --- |")
    for c in dict.fromkeys(r["char"] for r in rows):
        rs = [r for r in rows if r["char"] == c]
        lr = np.array([r["length_ratio"] for r in rs])
        pf = np.array([r["pressed_fraction"] for r in rs])
        done = [sum(r[k]["completion"] for r in rs) for k in ("dart", "plain")]
        covered = [sum(r[k]["strokes_covered"] for r in rs) for k in ("dart", "plain")]
        stray = [np.median([r[k]["stray_fraction"] for r in rs]) for k in ("dart", "plain")]
        jump = [np.median([r[f"{k}_jump_mm"] for r in rs]) for k in ("dart", "plain")]
        turn = [np.median([r[f"{k}_turn_deg"] for r in rs]) for k in ("dart", "plain")]
        print(f"| {c} | {len(rs)} | {np.median(lr):.2f} / {lr.max():.2f} | "
              f"{np.median(pf):.2f} / {pf.min():.2f} | {covered[0]} / {covered[1]} | "
              f"{done[0]} / {done[1]} | {stray[0]:.3f} / {stray[1]:.3f} | "
              f"{jump[0]:.1f} / {jump[1]:.1f} | {turn[0]:.1f} / {turn[1]:.1f} |")  # fmt: skip
    if args.out:
        io.write_json(Path(args.out), {"pressed_mm": args.pressed, "pairs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
