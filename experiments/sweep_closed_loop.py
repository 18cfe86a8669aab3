"""Train several config variants on the same data and score each one in closed loop.

    python experiments/sweep_closed_loop.py --out runs/sweep --seeds 2 \
        base= w1=model.window=1 drift3=augment.pose_drift_std=0.3

Each positional argument is NAME=OVERRIDE[,OVERRIDE...] (`calligrax.train` field=value
overrides on top of `--config`; an empty list is the config itself). Every variant trains
with the same data, steps and seed into `<out>/<NAME>/`, is evaluated there with
`calligrax.eval` (`--seeds` perturbation seeds, both conditions, no video), and one line per
variant and condition goes to stdout and `<out>/sweep.json`: completion rate, mean strokes
covered, Chamfer, IoU, stray ink and the offline validation RMSE next to it. This is how the
closed-loop design choices in the README were made; it is a research tool, not a test.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.eval import run as eval_run
from calligrax.eval.config import EvalConfig
from calligrax.train import dataset
from calligrax.train import run as train_run
from calligrax.train.config import resolve_config


def parse_variant(text: str) -> tuple[str, list[str]]:
    name, sep, rest = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"variant {text!r}: expected NAME=OVERRIDE[,OVERRIDE...] (or NAME=)")
    return name, [o for o in rest.split(",") if o]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variants", nargs="+", help="NAME=OVERRIDE[,OVERRIDE...]")
    parser.add_argument("--config", action="append", default=None, help="named config(s)")
    parser.add_argument("--out", default="runs/sweep")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--characters", default=None, help="evaluate a subset")
    args = parser.parse_args()
    out = Path(args.out)
    rows = []
    datasets: dict = {}
    for name, overrides in map(parse_variant, args.variants):
        cfg = resolve_config(args.config or ["default"], [*overrides, f"name={name}"])
        t0 = time.perf_counter()
        # Variants that share the data config share the loaded dataset.
        data_key = (cfg.data, cfg.model.image_size, cfg.model.glyph_size)
        if data_key not in datasets:
            datasets[data_key] = dataset.load_dataset(cfg)
        result = train_run.run(
            cfg, out / name, overwrite=True, progress=False, dataset=datasets[data_key]
        )
        train_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev_result = eval_run.evaluate_checkpoint(
            out / name,
            EvalConfig(seeds=args.seeds, video=False),
            characters=args.characters,
            out=out / name / "eval",
            progress=False,
        )
        eval_s = time.perf_counter() - t0
        offline = result.report["offline"]["val"]["all"]["trans_rmse_mm"] if result.report else None
        for cond in ("nominal", "perturbed"):
            s = ev_result.report["summary"][cond]
            per_char = {
                c: ev_result.report["per_character"][c][cond]["summary"].get("completion_rate")
                for c in ev_result.report["per_character"]
            }
            row = {
                "variant": name,
                "overrides": overrides,
                "condition": cond,
                "completion": s.get("completion_rate"),
                "per_character": per_char,
                "strokes_covered": s.get("stroke_coverage_mean_mean"),
                "chamfer_mm": s.get("chamfer_mm_mean"),
                "iou": s.get("iou_mean"),
                "stray": s.get("stray_fraction_mean"),
                "offline_val_rmse_mm": offline,
                "train_s": round(train_s, 1),
                "eval_s": round(eval_s, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
        (out / "sweep.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
