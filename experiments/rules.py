"""The planner's hand rules, each switched off alone and all together, over training seeds.

    python experiments/rules.py RUN [RUN ...] [--seeds 64] [--jobs 1] [--out runs/rules]

Each RUN is a training run folder (one per training seed; its chosen policy is evaluated).
For every setting of `SETTINGS` the run is evaluated with `eval seeds=N video=false` and the
setting's `rules` overrides into `<RUN>/eval_rules/<setting>/` (the setting "as trained" is the
run's own rules; `<RUN>/eval/` is reused where it holds the same seeds). What is complete is
not redone, so an interrupted study resumes. A setting is one process that evaluates every run
in one engine, so the runs of one config share its compilation; `--jobs N` runs N settings at
once (on one GPU they share it). Writes `<out>/RULES.md` and `<out>/rules.json`: per setting, nominal and
perturbed completion pooled over the runs (95 % Wilson interval), each run's count, and the
paired difference from "as trained" with a 95 % bootstrap interval over runs x episodes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from study import BOOTSTRAP, outcomes, paired_difference, run_processes

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.eval.config import CONDITIONS
from calligrax.task import metrics

SETTINGS = {
    "as trained": [],
    "all off": ["rules=none"],
    "press off": ["rules.press=false"],
    "safety_box off": ["rules.safety_box=false"],
    "max_turn_deg off": ["rules.max_turn_deg=none"],
    "lift_rise off": ["rules.lift_rise=none"],
    "press_step off": ["rules.press_step=none"],
    "lift_at_end off": ["rules.lift_at_end=none"],
    "lead_on off": ["rules.lead_on=none"],
    "approach off": ["rules.approach=none"],
    "plain's lift floors on": ["rules.rise_before_press=0.006", "rules.lift_above_press=0.003"],
}
"""Setting name -> `eval` overrides over the run's own rules, in the order they are run."""


def folder(run: Path, setting: str) -> Path:
    return run / "eval_rules" / setting.replace(" ", "_").replace("'", "")


def evaluate_setting(runs: list[Path], seeds: int, setting: str) -> None:
    """One setting of every run, one after another in one process and one engine."""
    from calligrax.eval import checkpoints  # noqa: PLC0415
    from calligrax.eval import run as eval_run  # noqa: PLC0415
    from calligrax.world import engine as world_engine  # noqa: PLC0415
    from calligrax.world import scene  # noqa: PLC0415

    engine = None
    for run in runs:
        out = folder(run, setting)
        if _complete(out / "report.json", seeds):
            continue
        own = run / "eval" / "report.json"
        if not SETTINGS[setting] and _complete(own, seeds):
            shutil.copytree(own.parent, out, dirs_exist_ok=True)
            continue
        if out.exists():
            shutil.rmtree(out)
        print(f"[{setting}] {run}", file=sys.stderr, flush=True)
        cfg = checkpoints.eval_config([f"seeds={seeds}", "video=false", *SETTINGS[setting]], run)
        if engine is None:  # evaluate_checkpoint's default engine, kept for the next run
            engine = world_engine.Engine(scene.load_model(), checkpoints.default_rollout())
        eval_run.evaluate_checkpoint(run, cfg, None, out, engine=engine, progress=False)


def _complete(report: Path, seeds: int) -> bool:
    return report.is_file() and json.loads(report.read_text())["seeds"] == list(range(seeds))


def table(runs: list[Path]) -> tuple[str, dict]:
    """RULES.md and its numbers."""
    reports = {
        s: [
            json.loads(p.read_text()) for r in runs if (p := folder(r, s) / "report.json").is_file()
        ]
        for s in SETTINGS
    }
    lines = [
        "# The planner's rules switched off",
        "",
        f"Runs: {', '.join(str(r) for r in runs)}. `eval seeds=N video=false` with the overrides "
        "of each setting; completed episodes pooled over the runs (95 % Wilson interval), each "
        "run's count, and the paired difference from the rules the runs were trained with "
        f"(95 % bootstrap over runs x episodes, {BOOTSTRAP} draws).",
        "",
        "| setting | overrides | nominal | per run | Δ nominal | perturbed | per run | Δ perturbed |",
        "| --- | --- | ---: | --- | ---: | ---: | --- | ---: |",
    ]
    numbers: dict = {}
    base = reports["as trained"]
    for setting, rules in SETTINGS.items():
        reps = reports[setting]
        if len(reps) < len(runs):
            lines.append(f"| {setting} | {' '.join(rules)} | missing {len(runs) - len(reps)} "
                         f"of {len(runs)} runs | | | | | |")  # fmt: skip
            continue
        cells, entry = [], {"rules": rules}
        for cond in CONDITIONS:
            each = [outcomes(r, cond) for r in reps]
            k, n = [int(e.sum()) for e in each], [len(e) for e in each]
            lo, hi = metrics.wilson_interval(sum(k), sum(n))
            entry[cond] = {"per_run": k, "n_per_run": n, "ci95": [lo, hi]}
            cells += [f"{sum(k)}/{sum(n)} [{lo:.2f}, {hi:.2f}]", "/".join(map(str, k))]
            if len(base) == len(runs) and rules:
                d, dlo, dhi = paired_difference([outcomes(r, cond) for r in base], each)
                entry[cond]["difference"] = [d, dlo, dhi]
                cells.append(f"{d:+.3f} [{dlo:+.3f}, {dhi:+.3f}]")
            else:
                cells.append("")
        numbers[setting] = entry
        lines.append(f"| {setting} | {' '.join(rules) or '(the run’s)'} | {' | '.join(cells)} |")
    return "\n".join(lines) + "\n", numbers


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--seeds", type=int, default=64, help="evaluation seeds per character")
    parser.add_argument("--jobs", type=int, default=1, help="settings evaluated at once")
    parser.add_argument("--out", type=Path, default=Path("runs/rules"))
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a job's process
    args = parser.parse_args()
    if args.one:
        evaluate_setting(args.runs, args.seeds, args.settings[0])
        return 0
    missing = [str(r) for r in args.runs if not r.is_dir()]
    if missing:
        raise SystemExit(f"error: no run folder {', '.join(missing)}")

    tasks = [
        ([sys.executable, __file__, *map(str, args.runs), "--one", "--seeds", str(args.seeds),
          "--settings", setting], args.out / "logs" / f"{folder(Path(), setting).name}.log")
        for setting in args.settings
    ]  # fmt: skip
    for log in run_processes(tasks, args.jobs):
        print(f"error: a setting's evaluations failed; see {log}", file=sys.stderr)
    text, numbers = table(args.runs)
    io.write_text_atomic(args.out / "RULES.md", text)
    io.write_json(args.out / "rules.json", numbers)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
