"""`calligrax expert` (`python -m calligrax.expert`): the scripted expert writes one character.

    python -m calligrax.expert 永 --out written.png [--style-seed N] [--box-size 0.1] [--plot xy.png]

The expert's plan (`calligrax.task.expert`) executed on the arm in C MuJoCo with ink
(`calligrax.world.cell`, the reference execution); the writing box is saved 200x200 grey, ink
dark on white, row 0 the character's top, column 0 its left. It prints the tracking and
writing errors, the compression while pressed, and the IK time.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np

from calligrax import cli, io
from calligrax.errors import ConfigError
from calligrax.task import expert, glyphs
from calligrax.viz import figures
from calligrax.world import cell, scene
from calligrax.world import ink as world_ink


def main(argv: Sequence[str] | None = None) -> int:
    """The scripted expert writes one character in C MuJoCo, to a PNG of its writing box."""
    parser = cli.ArgumentParser(prog="calligrax expert", description=main.__doc__)
    parser.add_argument("char", help="one character KanjiVG covers, e.g. 永")
    parser.add_argument("--out", default="written.png", help="PNG of the written writing box")
    parser.add_argument(
        "--style-seed", type=int, default=None, help="style seed (default: nominal style)"
    )
    parser.add_argument("--box-size", type=float, default=0.1, help="writing box side, m")
    parser.add_argument(
        "--plot", default=None, help="optional x-y plot PNG of commanded vs actual tip"
    )
    args = parser.parse_args(argv)
    if args.style_seed is not None and args.style_seed < 0:
        raise ConfigError(f"--style-seed {args.style_seed}: must be an integer >= 0")
    if args.box_size <= 0 or args.box_size > 0.15:
        raise ConfigError(
            f"--box-size {args.box_size} m: must be in (0, 0.15] (the sheet is 0.15 m)"
        )
    glyph = glyphs.load_glyph(args.char)
    io.check_output_file(args.out, "--out", ".png")  # before the arm moves
    if args.plot:
        io.check_output_file(args.plot, "--plot", ".png")
    model = scene.load_model()
    cfg = cell.CellConfig()
    box = glyphs.WritingBox(size=args.box_size)
    style = None if args.style_seed is None else expert.sample_style(args.style_seed)
    plan = expert.plan(
        glyph, box, style, start_tip_3=cell.home_tip(model), paper_z=cell.paper_z(model)
    )
    print(
        f"{args.char} (U+{ord(args.char):04X}): {glyph.num_strokes} strokes, {plan.num_steps} control steps "
        f"({plan.duration_s:.1f} s of writing)"
    )
    result = cell.execute(model, plan, cfg)
    ids = scene.scene_ids(model)
    paper_xy = tuple(model.body_pos[ids.paper_body][:2])
    image = world_ink.box_image(result.canvas_HxW, box.center_xy, box.size, paper_xy, cfg.ink)
    figures.save_png(args.out, image)
    track = result.tracking_error_m() * 1e3
    writing = result.writing_error_m() * 1e3
    compression = result.compression_T[plan.pen_down_T] * 1e3
    print(
        f"tracking error (3-D, all steps): median {np.median(track):.2f} mm, max {track.max():.2f} mm"
    )
    print(
        f"writing error (x-y, pen down):   median {np.median(writing):.2f} mm, max {writing.max():.2f} mm"
    )
    print(
        f"compression (pen down): median {np.median(compression):.2f} mm "
        f"(target {plan.style.press_depth * 1e3:.2f})"
    )
    print(
        f"IK: {result.ik_seconds / max(1, plan.num_steps - 1) * 1e3:.2f} ms per solve; "
        f"total {result.seconds:.1f} s wall"
    )
    print(
        f"wrote {args.out} ({image.shape[1]}x{image.shape[0]} px, the {box.size * 1e3:.0f} mm writing box)"
    )
    if args.plot:
        figures.save_png(args.plot, cell.plot_xy(result, box))
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
