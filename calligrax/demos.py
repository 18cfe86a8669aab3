"""`calligrax demos` (`python -m calligrax.demos`): expert demonstrations recorded to MCAP.

    python -m calligrax.demos [--characters 一人あ永書] [--per-character 20] [--out data/demos]
                              [--force] [--noise MM] [--holds RATE] [--start SCALE]

Generates the missing demonstrations through the batched engine (`calligrax.data.generate`:
the expert's own, or DART's with `--noise` and `--holds`) and prints how many, their size and
the time.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

from calligrax import cli
from calligrax.data import generate
from calligrax.task import dart


def main(argv: Sequence[str] | None = None) -> int:
    """Records expert demonstrations to MCAP through the batched engine."""
    parser = cli.ArgumentParser(prog="calligrax demos", description=main.__doc__)
    parser.add_argument(
        "--characters", default=generate.DEFAULT_CHARACTERS, help="characters to write"
    )
    parser.add_argument("--per-character", type=int, default=generate.DEFAULT_PER_CHARACTER)
    parser.add_argument("--out", default=generate.DEFAULT_OUT, help="output directory")
    parser.add_argument("--force", action="store_true", help="regenerate existing files")
    parser.add_argument(
        "--noise", type=float, default=0.0, metavar="MM",
        help="DART: std of the x-y drift injected into the expert's execution, mm (0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--holds", type=float, default=0.0, metavar="RATE",
        help="DART: per-step chance that the execution stalls for "
        f"{dart.NoiseConfig.hold_steps} steps",
    )  # fmt: skip
    parser.add_argument(
        "--start", type=float, default=dart.NoiseConfig.start_scale, metavar="SCALE",
        help="DART: the executions start from initial joints perturbed at this pose scale "
        "(1: evaluation's spread, 0: home)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    noise = dart.NoiseConfig(
        drift_m=args.noise * 1e-3, hold_rate=args.holds, start_scale=args.start
    )
    t0 = time.perf_counter()
    paths = generate.generate(
        args.characters, args.per_character, args.out, args.force, noise=noise
    )
    size = sum(p.stat().st_size for p in paths)
    print(
        f"{len(paths)} demonstrations in {args.out} ({size / 2**20:.1f} MiB) "
        f"in {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
