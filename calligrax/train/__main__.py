"""`python -m calligrax.train`: trains the policy on the expert demonstrations.

    python -m calligrax.train [--config NAME ...] [--steps N] [--out DIR] [--resume DIR]
                              [--overwrite] [--set model.latent_dim=32 ...] [field=value ...]

Config is typed frozen dataclasses (`TrainConfig` and its sections) with the default in code,
the recipe `make train` runs on any machine (docs/decisions.md#one-default). A named config
`calligrax/configs/NAME.json` holds overrides on top of it (`default`: none; `plain`: behaviour
cloning alone; `full`: a larger model; `ablation_*`: the paper's ablations); several
`--config` apply in order (`--config full --config ablation_no_vae` is the ablation of the
larger model). `--set field=value` (or a bare `field=value`) sets any field, the value parsed
with the field's type.

It generates the demonstrations first when they are missing, then trains (`rounds.train_all`:
the plain loop of `calligrax.train.run`, then DAgger's rounds where the config has them) and
prints the run folder and the offline errors.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from calligrax import cli, devices
from calligrax.errors import ConfigError
from calligrax.train import checkpoint
from calligrax.train.config import (
    apply_overrides,
    available_configs,
    config_from_dict,
    resolve_config,
)
from calligrax.train.rounds import train_all


def main(argv: Sequence[str] | None = None) -> int:
    """Trains the policy on the expert demonstrations (generating them first when missing)."""
    parser = cli.ArgumentParser(prog="calligrax train", description=main.__doc__)
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="NAME",
        help=f"named config from calligrax/configs ({', '.join(available_configs())}) or a "
        ".json path; repeat to stack; default: 'default', on every machine",
    )
    parser.add_argument("--steps", type=int, help="total optimizer steps (overrides the config)")
    parser.add_argument("--out", help="run folder (default runs/<name>-<timestamp>)")
    parser.add_argument(
        "--resume", metavar="DIR", help="continue a run folder from its newest checkpoint"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    parser.add_argument(
        "--stop-at", type=int, metavar="N", help="stop after N steps (with a checkpoint)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    cli.add_overrides(
        parser,
        "override a config field, e.g. --set model.latent_dim=32 (repeatable)",
    )
    args = parser.parse_intermixed_args(argv)  # FIELD=VALUE before and after flags
    devices.initialize()
    devices.check_shared_folder(bool(args.out or args.resume), "--out DIR (or --resume DIR)")

    sets = [*args.set, *args.overrides]
    if args.steps is not None:
        sets.append(f"steps={args.steps}")
    if args.resume:
        if args.config:
            raise ConfigError(
                "--resume continues with the run's saved config: drop --config, use --set"
            )
        meta = checkpoint.read_meta(args.resume)
        cfg = apply_overrides(config_from_dict(meta["config"]), *sets)
    else:
        cfg = resolve_config(args.config, sets)  # no --config: the default, on any machine
    result = train_all(
        cfg,
        run_dir=args.out,
        resume=args.resume,
        overwrite=args.overwrite,
        stop_at=args.stop_at,
        progress=not args.no_progress,
    )
    print(f"run folder: {result.run_dir} (step {result.step}, {result.steps_per_s:.2f} steps/s)")
    if result.report is not None:
        for split in ("val", "train"):
            r = result.report["offline"].get(split, {}).get("all")
            if r:
                print(
                    f"{split}: translation RMSE {r['trans_rmse_mm']:.2f} mm (hold "
                    f"{r['hold_rmse_mm']:.2f}), rotation {r['rot_err_deg']:.2f} deg, image MSE "
                    f"{r['image_mse']:.5f} over {r['windows']} windows"
                )
        print(f"per character: {result.run_dir / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
