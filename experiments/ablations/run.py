"""The paper's ablation study: the model and its five ablations, same data, budget and seeds.

    python experiments/ablations/run.py [--base default|full] [--seeds 16] [--steps N]
                                        [--characters 一人あ永書] [--runs runs/ablations]

`make ablations` runs it. Each variant is the base config plus one ablation config of
`calligrax/configs/` (`ablation_uni_lstm`, `ablation_no_vae`, `ablation_resnet`,
`ablation_no_image_aug`, `ablation_no_pose_aug`), trained with the same steps, batch and seed
on the same demonstrations of `--characters` (one character: the paper's per-character mode)
into `<runs>/<variant>/`, then evaluated in closed loop on the same
perturbation seeds (`calligrax.eval`, both conditions) into `<runs>/<variant>/eval/`. A
variant whose run or evaluation is already complete is not redone, so an interrupted study
resumes. Then `experiments/ablations/RESULTS.md` gets the tables (completion with 95% Wilson
intervals, Chamfer and IoU, on the most complex character and over all of them, nominal and
perturbed) and `experiments/ablations/figures/` the written characters and x-y plots of every
variant. Everything below the line `<!-- reading -->` of RESULTS.md (the hand-written
reading of the results) is kept when the file is rewritten.

On the 2-core CPU the default (CPU-size model, 16 seeds) takes about 6 x (6 + 15) minutes;
`--base full` is the GPU recipe (the large model, then DAgger's rounds).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import jax

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax.eval import run as eval_run
from calligrax.eval.config import EvalConfig
from calligrax.task import glyphs
from calligrax.train import rounds
from calligrax.train.config import resolve_config

HERE = Path(__file__).resolve().parent
VARIANTS = (
    ("model", None, "The model (FPN encoder, VAE, BiLSTM, both augmentations)"),
    ("uni_lstm", "ablation_uni_lstm", "W/O bidirectional LSTM (uni-directional)"),
    ("no_vae", "ablation_no_vae", "W/O variational encoder (z = mu, no KL)"),
    ("resnet", "ablation_resnet", "W/O feature pyramid (plain ResNet encoder)"),
    ("no_image_aug", "ablation_no_image_aug", "W/O image augmentation"),
    ("no_pose_aug", "ablation_no_pose_aug", "W/O pose augmentation"),
)
READING_MARK = "<!-- reading -->"


def run_variant(name, ablation, args) -> dict:
    """Trains (unless done) and evaluates (unless done) one variant; returns its report.json."""
    run_dir = Path(args.runs) / name
    names = [args.base] + ([ablation] if ablation else [])
    sets = [f"name={name}", f"data.characters={args.characters}"]
    sets += [f"steps={args.steps}"] if args.steps else []
    cfg = resolve_config(names, sets)
    print(f"[{name}] {cfg.steps} training steps into {run_dir}", file=sys.stderr, flush=True)
    rounds.train_or_resume(cfg, run_dir)
    eval_dir = run_dir / "eval"
    report_path = eval_dir / "report.json"
    if report_path.is_file():
        report = json.loads(report_path.read_text())
        if report["seeds"] == list(range(args.seeds)) and report["characters"] == args.characters:
            return report
    if eval_dir.exists():
        shutil.rmtree(eval_dir)  # an incomplete or different evaluation
    print(f"[{name}] evaluating {args.seeds} seeds into {eval_dir}", file=sys.stderr, flush=True)
    cfg_eval = EvalConfig(seeds=args.seeds, video=False)
    return eval_run.evaluate_checkpoint(run_dir, cfg_eval, args.characters, eval_dir).report


def _strokes(char: str) -> str:
    n = len(glyphs.load_glyph(char).strokes)
    return f"{n} stroke" + ("s" if n != 1 else "")


def _rate(summary: dict) -> str:
    lo, hi = summary["completion_ci95"]
    n = summary["n"]
    k = round(summary["completion_rate"] * n)
    return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def _row(label: str, s_nom: dict, s_per: dict) -> str:
    cells = [label]
    for s in (s_nom, s_per):
        cells += [
            _rate(s),
            f"{s['strokes_covered_mean']:.2f}/{s['num_strokes_mean']:.0f}",
            f"{s['chamfer_mm_mean']:.2f}",
            f"{s['iou_mean']:.3f}",
        ]
    return "| " + " | ".join(cells) + " |"


def _devices(args) -> str:
    """The devices the evaluations ran on (each eval's timing.json), this one if unrecorded.

    Why not just this process's device: a study may be trained and evaluated elsewhere (a GPU
    machine) and only tabulated here, when every variant is already done."""
    kinds = []
    for name, _, _ in VARIANTS:
        timing = Path(args.runs) / name / "eval" / "timing.json"
        try:
            kind = json.loads(timing.read_text())["device"]
        except (OSError, ValueError, KeyError):
            kind = str(jax.devices()[0].device_kind)
        kinds += [kind] if kind not in kinds else []
    return ", ".join(kinds)


def results_markdown(reports: dict, args, wall_s: float) -> str:
    chars = args.characters
    hardest = max(chars, key=lambda c: len(glyphs.load_glyph(c).strokes))
    any_report = next(iter(reports.values()))
    head = (
        "| variant | nominal completed [95% CI] | strokes | Chamfer [mm] | IoU "
        "| perturbed completed [95% CI] | strokes | Chamfer [mm] | IoU |\n"
        "| --- | --- | ---: | ---: | ---: | --- | ---: | ---: | ---: |"
    )
    lines = [
        "# Ablation study",
        "",
        f"Written by `experiments/ablations/run.py` (`make ablations`): base config `{args.base}`, "
        f"every variant trained {any_report['source'].get('step')} steps on the same "
        f"demonstrations with the same seed, then evaluated in closed loop on perturbation "
        f"seeds 0..{args.seeds - 1} of characters {chars}, nominal and perturbed (lighting "
        f"scale {any_report['conditions']['perturbed']['lighting_scale']}, pose scale "
        f"{any_report['conditions']['perturbed']['pose_scale']}). Evaluated on: "
        f"{_devices(args)}; the whole study took "
        f"{wall_s / 60:.0f} min in this invocation (variants already done are not redone).",
        "",
        "Completion: every stroke covered over >= 80 % of its length within 2 mm, and <= 10 % "
        "of the ink farther than 3 mm from the reference (`calligrax/metrics.py`). Strokes: "
        "mean strokes covered / strokes. Chamfer: ink skeleton against the KanjiVG centrelines.",
        "",
        f"## The most complex character, {hardest} ({_strokes(hardest)})",
        "",
        head,
    ]
    for name, _, label in VARIANTS:
        pc = reports[name]["per_character"][hardest]
        lines.append(_row(label, pc["nominal"]["summary"], pc["perturbed"]["summary"]))
    lines += ["", f"## All characters ({chars})", "", head]
    for name, _, label in VARIANTS:
        s = reports[name]["summary"]
        lines.append(_row(label, s["nominal"], s["perturbed"]))
    lines += ["", "## Per character, completion (nominal / perturbed)", ""]
    lines.append("| variant | " + " | ".join(chars) + " |")
    lines.append("| --- |" + " --- |" * len(chars))
    for name, _, label in VARIANTS:
        cells = []
        for c in chars:
            pc = reports[name]["per_character"][c]
            cells.append(
                f"{pc['nominal']['summary']['completion_rate']:.2f} / "
                f"{pc['perturbed']['summary']['completion_rate']:.2f}"
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Figures",
        "",
        "`figures/<variant>_canvases.png`: the written characters (top row nominal, then "
        "perturbed seeds; green frame = complete); `figures/<variant>_xy.png`: pen-down tip "
        "paths, closed loop (red) against the expert (blue).",
        "",
        "![written characters of the model](figures/model_canvases.png)",
        "",
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="default", help="base named config (GPU: full)")
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=None, help="override the base's steps")
    parser.add_argument(
        "--characters", default="一人あ永書", help="trained and evaluated (one: per-character mode)"
    )
    parser.add_argument("--runs", default="runs/ablations")
    parser.add_argument("--results", default=str(HERE / "RESULTS.md"))
    args = parser.parse_args()
    t0 = time.perf_counter()
    reports = {}
    for name, ablation, _ in VARIANTS:
        reports[name] = run_variant(name, ablation, args)
    fig_dir = Path(args.results).parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for name, _, _ in VARIANTS:
        src = Path(args.runs) / name / "eval" / "figures"
        shutil.copyfile(src / "canvases.png", fig_dir / f"{name}_canvases.png")
        shutil.copyfile(src / "xy.png", fig_dir / f"{name}_xy.png")
    results = Path(args.results)
    reading = ""
    if results.is_file() and READING_MARK in results.read_text():
        reading = results.read_text().split(READING_MARK, 1)[1]
    text = results_markdown(reports, args, time.perf_counter() - t0)
    tmp = results.with_suffix(".tmp")
    tmp.write_text(text + READING_MARK + (reading or "\n"))
    tmp.replace(results)
    print(f"wrote {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
