"""The make-train recipe over several training seeds: is a result the recipe's or one run's?

    python experiments/train_seeds.py [--seeds-train 0 1 2] [--seeds 64] [--config default]
                                      [--runs runs/train_seeds] [field=value ...]

Trains the recipe (`--config`, the one `make train` uses on this machine by default) once per
training seed (`seed=S`, the root of every PRNG key of a run) into `<runs>/seed<S>/`, and
evaluates each in closed loop with `calligrax.eval` over `--seeds` perturbation seeds (both
conditions, no video) into `<runs>/seed<S>/eval/` (`study.train_and_eval`, which records
where each part ran in `<runs>/seed<S>/where.json`). A seed whose run or evaluation is
complete is not redone, so an interrupted study resumes. It writes `<runs>/SEEDS.md`: per character and
condition, each seed's completion and the pooled completion over all of them with its 95 %
Wilson interval (episodes of every seed together), and `<runs>/seeds.json` with the numbers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import study

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.errors import CalligraxError
from calligrax.eval.config import CONDITIONS


def seeds_markdown(reports: dict[int, dict], config: str = "default") -> tuple[str, dict]:
    """SEEDS.md and its numbers: per character and condition, each seed's and the pooled rate."""
    chars = next(iter(reports.values()))["characters"]
    numbers: dict = {}
    head = " | ".join(f"seed {s}" for s in reports)
    lines = [
        f"# `--config {config}` over training seeds",
        "",
        f"Completed episodes per training seed and pooled over {len(reports)} seeds (95 % "
        "Wilson interval over the pooled episodes).",
        "",
        f"| character | condition | {head} | pooled [95 % CI] |",
        "| --- | --- |" + " ---: |" * (len(reports) + 1),
    ]
    for c in [*chars, "all"]:
        for cond in CONDITIONS:
            entry = study.pooled(reports.values(), cond, chars if c == "all" else c)
            numbers.setdefault(c, {})[cond] = entry
            ks, ns, (lo, hi) = entry["per_seed"], entry["n_per_seed"], entry["ci95"]
            cells = " | ".join(f"{k}/{n}" for k, n in zip(ks, ns, strict=True))
            lines.append(
                f"| {c} | {cond} | {cells} | {sum(ks)}/{sum(ns)} "
                f"{sum(ks) / max(1, sum(ns)):.2f} [{lo:.2f}, {hi:.2f}] |"
            )
    return "\n".join(lines) + "\n", numbers


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds-train", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--seeds", type=int, default=64, help="evaluation seeds per character")
    parser.add_argument("--config", default="default")
    parser.add_argument("--runs", default="runs/train_seeds")
    parser.add_argument("overrides", nargs="*", help="config overrides, field=value")
    args = parser.parse_args()
    runs = Path(args.runs)
    try:
        reports = {
            s: study.train_and_eval(
                study.Job((args.config,), (*args.overrides, f"name=seed{s}"), s, runs / f"seed{s}"),
                args.seeds,
            )
            for s in args.seeds_train
        }
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    text, numbers = seeds_markdown(reports, args.config)
    io.write_text_atomic(runs / "SEEDS.md", text)
    summary = {"config": args.config, "overrides": args.overrides, "seeds": args.seeds,
               "numbers": numbers}  # fmt: skip
    io.write_json(runs / "seeds.json", summary)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
