"""`calligrax data` (`python -m calligrax.data`): check demonstration folders, draw a contact sheet.

    python -m calligrax.data check DIR
    python -m calligrax.data sheet DIR --out sheet.png [--per-character 4] [--cell 128]

`check` reads and checks every `DIR/*.mcap` (see `calligrax.data.recordings.read_demo`), prints one
line per file and a summary, and exits 1 with `error: <file>: <what>` on the first bad file.
`sheet` draws the folder's contact sheet (`calligrax.data.sheet`).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from calligrax import cli
from calligrax.data.folders import check_dir
from calligrax.data.sheet import make_sheet


def main(argv: Sequence[str] | None = None) -> int:
    """Command line for demonstration folders: check them, and draw a contact sheet."""
    parser = cli.ArgumentParser(prog="calligrax data", description=main.__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    check = commands.add_parser("check", help="check every DIR/*.mcap demonstration")
    check.add_argument("dir", help="folder of demonstration .mcap files")
    sheet = commands.add_parser(
        "sheet",
        help="contact sheet: per character, last camera frames and written canvases"
        " (labels are codepoints: cv2 cannot draw CJK glyphs)",
    )
    sheet.add_argument("dir", help="folder of demonstration .mcap files")
    sheet.add_argument("--out", required=True, help="PNG file to write")
    sheet.add_argument("--per-character", type=int, default=4, help="demonstrations per row")
    sheet.add_argument("--cell", type=int, default=128, help="image side in a tile [px]")
    args = parser.parse_args(argv)

    if args.command == "check":
        for line in check_dir(args.dir, progress=sys.stderr.isatty()):
            print(line)
    else:
        n_chars, n_demos = make_sheet(args.dir, args.out, args.per_character, args.cell)
        print(f"wrote {args.out}: {n_chars} characters, {n_demos} demonstrations")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
