"""Recipes over training seeds, side by side: plain cloning and the default (DAgger) recipe.

    python experiments/recipes.py [--seeds-train 0 1 2] [--seeds 64] [--jobs 1]
                                  [--runs runs/recipes] [--recipes plain default] [--every-round]

Each recipe is a named config (`plain`, `default`, `dart`, ...) trained per training seed into
`<runs>/<recipe>/seed<S>/` and evaluated with `eval --seeds N` (no video), one
`experiments/study.py` job each (its log in `<runs>/logs/`). A DAgger run keeps every
checkpoint; its own `eval/` is of the
policy the run chose (`train.dagger.choose`); with `--every-round` the checkpoint at the end of
each round r (step `steps - (rounds - r) * steps_per_round`) is evaluated too, into
`<runs>/<recipe>/seed<S>/eval_round<r>/` (a copy of `eval/` where the run chose it). What is
complete is not redone. `--jobs N` runs N of these processes at once (on one GPU they share
it). Writes `<runs>/RECIPES.md` and `<runs>/recipes.json`: per recipe (and round), nominal and perturbed
completion pooled over the training seeds with its 95 % Wilson interval, each seed's count,
and the planner rules every evaluation ran with.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import study

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.errors import CalligraxError
from calligrax.eval.config import CONDITIONS
from calligrax.train import dagger
from calligrax.train.config import resolve_config


def job(recipe: str, seed: int, args) -> study.Job:
    """One recipe and training seed; a DAgger run keeps every checkpoint (for --every-round)."""
    keep = ("keep_checkpoints=0",) if rounds(recipe) else ()
    return study.Job(
        (recipe,), (*keep, f"name=seed{seed}"), seed, Path(args.runs) / recipe / f"seed{seed}"
    )


def round_evals(recipe: str, seed: int, args) -> list[tuple[list[str], Path]]:
    """The evaluations (command, log) of a DAgger run's round checkpoints not done yet; the
    run's choice is copied where it chose a round's end."""
    run = Path(args.runs) / recipe / f"seed{seed}"
    chosen = json.loads((run / "eval" / "report.json").read_text())["source"]["path"]
    tasks = []
    for r, step in rounds(recipe):
        out = run / f"eval_round{r}"
        if (out / "report.json").is_file():
            continue
        ckpt = run / f"ckpt_{step:08d}"
        if Path(chosen).name == ckpt.name:
            shutil.copytree(run / "eval", out)  # the run chose this round's policy
            continue
        cmd = [sys.executable, "-m", "calligrax.eval", "--checkpoint", str(ckpt), "--seeds",
               str(args.seeds), "--no-video", "--no-progress", "--out", str(out)]  # fmt: skip
        tasks.append((cmd, Path(args.runs) / "logs" / f"{recipe}_seed{seed}_round{r}.log"))
    return tasks


def rounds(recipe: str) -> list[tuple[int, int]]:
    """(round, the step its updates end at) of a recipe's DAgger rounds (none: [])."""
    return list(enumerate(dagger.round_starts(resolve_config([recipe]))[1:], start=1))


def rows(args) -> list[tuple[str, list[Path]]]:
    """(row label, each seed's report.json) in table order."""
    out = []
    for recipe in args.recipes:
        base = Path(args.runs) / recipe
        rs = rounds(recipe) if args.every_round else []
        for r, _ in [*rs, (None, None)]:
            name = "eval" if r is None else f"eval_round{r}"
            label = recipe if r is None else f"{recipe} round {r}"
            if r is None and rounds(recipe):
                label = f"{recipe}, the run's choice"
            out.append(
                (label, [base / f"seed{s}" / name / "report.json" for s in args.seeds_train])
            )
    return out


def table(args) -> tuple[str, dict]:
    lines = [
        "# Recipes over training seeds",
        "",
        f"`eval --seeds {args.seeds}` per training seed ({', '.join(map(str, args.seeds_train))});"
        " completed episodes pooled over the seeds, 95 % Wilson interval; each seed's count.",
        "",
        "| recipe | nominal | per seed | perturbed | per seed | rules |",
        "| --- | ---: | --- | ---: | --- | --- |",
    ]
    numbers = {}
    for label, paths in rows(args):
        reports = [json.loads(p.read_text()) for p in paths if p.is_file()]
        if len(reports) < len(paths):
            lines.append(f"| {label} | missing {len(paths) - len(reports)} of {len(paths)} |")
            continue
        cells, entry = [], {}
        for cond in CONDITIONS:
            entry[cond] = study.pooled(reports, cond)
            ks, ns, (lo, hi) = (
                entry[cond]["per_seed"],
                entry[cond]["n_per_seed"],
                entry[cond]["ci95"],
            )
            cells += [f"{sum(ks)}/{sum(ns)} [{lo:.2f}, {hi:.2f}]", "/".join(map(str, ks))]
        rules = reports[0].get("rules") or {}
        planner = rules.get("planner", rules)
        off = [k for k, v in planner.items() if v is None or v is False]
        entry["rules_off"] = off
        numbers[label] = entry
        lines.append(
            f"| {label} | {' | '.join(cells)} | {'all on' if not off else 'off: ' + ', '.join(off)} |"
        )
    return "\n".join(lines) + "\n", numbers


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds-train", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--seeds", type=int, default=64, help="evaluation seeds per character")
    parser.add_argument("--recipes", nargs="+", default=["plain", "default"])
    parser.add_argument(
        "--every-round", action="store_true", help="also evaluate each DAgger round's checkpoint"
    )
    parser.add_argument("--runs", default="runs/recipes")
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()
    jobs = [job(r, s, args) for r in args.recipes for s in args.seeds_train]
    try:
        study.run_jobs(jobs, args.seeds, args.jobs, Path(args.runs))
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if args.every_round:
        tasks = [t for r in args.recipes for s in args.seeds_train for t in round_evals(r, s, args)]
        failed = study.run_processes(tasks, args.jobs)
        if failed:
            print(f"error: evaluations failed; see {', '.join(map(str, failed))}", file=sys.stderr)
    text, numbers = table(args)
    io.write_text_atomic(Path(args.runs) / "RECIPES.md", text)
    io.write_json(Path(args.runs) / "recipes.json", {"seeds": args.seeds, "numbers": numbers})
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
