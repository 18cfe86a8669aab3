"""`calligrax write` (`python -m calligrax.write`): the learned policy writes one character.

    python -m calligrax.write 花 --out written.png [--checkpoint RUN] [--video written.mp4]
        [--rules FIELD=VALUE ...]

A checkpoint's policy (default: the latest run under runs/) writes CHAR once in evaluation's
nominal condition (`calligrax.eval.write`), with the checkpoint's planner rules or, as
`calligrax eval --rules`, others over them; it prints whether the writing completes and its
Chamfer distance to KanjiVG's strokes.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from calligrax import cli, io
from calligrax.eval import write
from calligrax.eval.checkpoints import eval_config, latest_run


def main(argv: Sequence[str] | None = None) -> int:
    """The learned policy writes one character once, to a PNG of its writing box."""
    parser = cli.ArgumentParser(prog="calligrax write", description=main.__doc__)
    parser.add_argument("char", help="one character KanjiVG covers, trained on or not, e.g. 花")
    parser.add_argument("--out", default="written.png", help="PNG of the written writing box")
    parser.add_argument(
        "--checkpoint", help="run folder, <run>/latest or ckpt_* (default: latest run in runs/)"
    )
    parser.add_argument("--video", help="optional MP4 of the episode beside its writing box")
    cli.add_rules(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    sets = cli.rules_overrides(args.rules)
    cfg = eval_config(sets)  # a bad rule fails before anything is read
    if sets:  # over the checkpoint's own
        cfg = eval_config(sets, args.checkpoint or latest_run(io.RUNS_DIR))
    written = write.write_checkpoint(
        args.checkpoint, args.char, args.out, args.video, cfg, rules=cfg.rules,
        progress=not args.no_progress,
    )  # fmt: skip
    s = written.scores
    chamfer = f"{s['chamfer_mm']:.2f} mm" + (" (no ink)" if s["ink_fraction"] == 0 else "")
    print(
        f"{args.char} (U+{ord(args.char):04X}, {written.training}): {s['num_strokes']} strokes, "
        f"{written.steps} control steps"
    )
    print(
        f"complete: {'yes' if s['completion'] else 'no'} ({s['strokes_covered']}/"
        f"{s['num_strokes']} strokes covered, stray ink {s['stray_fraction']:.3f}); "
        f"Chamfer {chamfer}"
    )
    image = written.box_HxW
    print(
        f"wrote {args.out} ({image.shape[1]}x{image.shape[0]} px, the "
        f"{cfg.box.size * 1e3:.0f} mm writing box)" + (f" and {args.video}" if args.video else "")
    )
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
