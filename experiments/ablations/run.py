"""The paper's ablation study: the model and its five ablations over training seeds, on plain
cloning and on the default (DAgger) recipe.

    python experiments/ablations/run.py [--settings plain default] [--seeds-train 0 1 2]
                                        [--seeds 64] [--jobs 1] [--runs runs/ablations]
                                        [--results experiments/ablations/RESULTS.md]
                                        [--variants NAME ...] [--report]
                                        [field=value ...]

`make ablations` runs it. A setting is a named config: `plain` (behaviour cloning alone, the
paper's setting) or `default` (the DAgger recipe `make train` runs). Each variant is the
setting plus one ablation config of `calligrax/configs/` (`ablation_uni_lstm`,
`ablation_no_vae`, `ablation_resnet`, `ablation_no_image_aug`, `ablation_no_pose_aug`; none for
the model) and the overrides, trained per training seed on the setting's demonstrations into
`<runs>/<setting>/<variant>/seed<S>/`, and the policy the run chose evaluated with
`eval --seeds N --no-video` into its `eval/`: one `experiments/study.py` job each, `--jobs` of
them at once (on one GPU they share it), each job's log in `<runs>/logs/`. A job already
trained and evaluated is not redone, so an interrupted study resumes; so is a job run on
another machine whose run folder came back without its checkpoints (`config.json`,
`where.json`, `eval/report.json` and `eval/figures/`: `study.finished`).

Then `--results` (RESULTS.md) gets, per setting: each variant's nominal and perturbed
completion pooled over the training seeds (95 % Wilson interval), each seed's rate, the paired
difference from the model (`study.paired_difference`), one verdict per paper claim
(`verdict`), where each job ran and its wall time; `<runs>/ablations.json` the numbers;
`figures/<setting>/<variant>_{canvases,xy}.png` the first training seed's written characters
and x-y plots. Everything below the line `<!-- reading -->` of RESULTS.md (the hand-written
reading) is kept when the file is rewritten. RESULTS.md is written from the jobs finished so
far, each setting over the training seeds whose every variant is finished, and lists the jobs
still to run: `--variants` runs only those variants' jobs (a study spread over machines), and
`--report` runs none.

The whole study is 36 jobs. A plain job took 12 to 34 min on the 2-core CPU, and twelve of
them 13 min on one H200 with `--jobs 6`; a default job, 27 to 34 min on the CPU
(docs/benchmarks.md#ablations).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/, for study.py
import study

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.errors import CalligraxError
from calligrax.eval.config import CONDITIONS

HERE = Path(__file__).resolve().parent
READING_MARK = "<!-- reading -->"
SETTINGS = {
    "plain": "behaviour cloning alone, the paper's setting (`--config plain`)",
    "default": "the default recipe, DAgger's rounds after the plain updates (`make train`)",
}
"""Setting (a named config) -> what it is, for RESULTS.md."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of the study.

    Attributes:
      name: its folder name.
      config: the ablation's named config (None: the model).
      label: its row label.
      component: what the ablation removes, as the paper's claim names it (None: the model).
    """

    name: str
    config: str | None
    label: str
    component: str | None


VARIANTS = (
    Variant("model", None, "The model (FPN encoder, VAE, BiLSTM, both augmentations)", None),
    Variant("uni_lstm", "ablation_uni_lstm", "W/O bidirectional LSTM (uni-directional)",
            "the bidirectional LSTM"),
    Variant("no_vae", "ablation_no_vae", "W/O variational encoder (z = mu, no KL)",
            "the variational encoder"),
    Variant("resnet", "ablation_resnet", "W/O feature pyramid (plain ResNet encoder)",
            "the feature pyramid"),
    Variant("no_image_aug", "ablation_no_image_aug", "W/O image augmentation",
            "image augmentation"),
    Variant("no_pose_aug", "ablation_no_pose_aug", "W/O pose augmentation", "pose augmentation"),
)  # fmt: skip

VERDICT_RULE = (
    "A claim is that removing the component lowers completion. Per condition it is "
    "**reproduced** where the 95 % interval of Δ (the ablation minus the model) lies entirely "
    "below 0, **refuted** (the component does not help, or hurts) where it lies entirely at or "
    "above 0, and **undecided at this sample size** where it contains 0 and negative values."
)


def verdict(lo: float, hi: float) -> str:
    """The claim that removing a component lowers completion, judged by the 95 % interval
    [lo, hi] of Δ (the ablation minus the model): see `VERDICT_RULE`."""
    if hi < 0:
        return "reproduced"
    if lo >= 0:
        return "refuted"
    return "undecided at this sample size"


def jobs(setting: str, seeds_train, runs: Path, overrides) -> dict[tuple[str, int], study.Job]:
    """(variant, training seed) -> its job, seed by seed (a seed's variants run together)."""
    return {
        (v.name, s): study.Job(
            (setting, *([v.config] if v.config else [])),
            (*overrides, f"name={setting}-{v.name}-seed{s}"),
            s,
            runs / setting / v.name / f"seed{s}",
        )
        for s in seeds_train
        for v in VARIANTS
    }


def _share(entry: dict) -> float:
    """The pooled rate of a `study.pooled` entry."""
    return sum(entry["per_seed"]) / sum(entry["n_per_seed"])


def _delta(d: tuple[float, float, float]) -> str:
    return f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]"


def setting_numbers(reports: dict[str, list[dict]]) -> dict:
    """Per variant and condition of one setting: `study.pooled` over its seeds' reports, with
    "difference" (Δ, lo, hi; `study.paired_difference` against the model) and "verdict"."""
    base = {c: [study.outcomes(r, c) for r in reports["model"]] for c in CONDITIONS}
    numbers: dict = {}
    for v in VARIANTS:
        for cond in CONDITIONS:
            entry = study.pooled(reports[v.name], cond)
            if v.config:
                other = [study.outcomes(r, cond) for r in reports[v.name]]
                entry["difference"] = list(study.paired_difference(base[cond], other))
                entry["verdict"] = verdict(*entry["difference"][1:])
            numbers.setdefault(v.name, {})[cond] = entry
    return numbers


def setting_markdown(
    setting: str, reports: dict[str, list[dict]], seeds_train
) -> tuple[list[str], dict]:
    """RESULTS.md's section of one setting and its numbers."""
    numbers = setting_numbers(reports)
    chars = reports["model"][0]["characters"]
    seeds = "/".join(map(str, seeds_train))
    lines = [
        f"## `{setting}`: {SETTINGS.get(setting, 'a named config')}",
        "",
        f"Training seeds {', '.join(map(str, seeds_train))}.",
        "",
        f"| variant | nominal [95 % CI] | per seed ({seeds}) | Δ nominal [95 % CI] "
        f"| perturbed [95 % CI] | per seed ({seeds}) | Δ perturbed [95 % CI] |",
        "| --- | ---: | --- | ---: | ---: | --- | ---: |",
    ]
    for v in VARIANTS:
        cells = [v.label]
        for cond in CONDITIONS:
            e = numbers[v.name][cond]
            ks, ns, (lo, hi) = e["per_seed"], e["n_per_seed"], e["ci95"]
            cells += [
                f"{sum(ks)}/{sum(ns)} {_share(e):.2f} [{lo:.2f}, {hi:.2f}]",
                " / ".join(f"{k / n:.2f}" for k, n in zip(ks, ns, strict=True)),
                _delta(e["difference"]) if "difference" in e else "",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Per character, pooled over the seeds (nominal / perturbed):", ""]
    lines += ["| variant | " + " | ".join(chars) + " |", "| --- |" + " ---: |" * len(chars)]
    for v in VARIANTS:
        rates = [
            " / ".join(
                f"{_share(study.pooled(reports[v.name], cond, c)):.2f}" for cond in CONDITIONS
            )
            for c in chars
        ]
        lines.append(f"| {v.label} | " + " | ".join(rates) + " |")
    lines += ["", "The paper's claims (the rule above):", ""]
    for v in VARIANTS[1:]:
        e = numbers[v.name]
        parts = [f"{c} {e[c]['verdict']} (Δ {_delta(e[c]['difference'])})" for c in CONDITIONS]
        lines.append(f"- Removing {v.component} lowers completion: {'; '.join(parts)}.")
    lines += [
        "",
        f"![the model's written characters, `{setting}`, training seed {seeds_train[0]}]"
        f"(figures/{setting}/model_canvases.png)",
        "",
    ]
    return lines, numbers


def _minutes(entries) -> float | None:
    walls = [e["wall_s"] for e in entries if e]
    return sum(walls) / 60 if walls else None


def _duration(minutes: float) -> str:
    return f"{minutes:.0f} min" if minutes < 120 else f"{minutes / 60:.1f} h"


def where_markdown(wheres: dict[str, dict[str, list[dict]]], seeds_by_setting, wall_s: float):
    """RESULTS.md's section on where each job ran: machine, device, wall times, total."""
    lines = [
        "## Where it ran",
        "",
        "Per job (one variant and training seed), from its run's `where.json`: the machine, the "
        "device, the training's wall time (summed over the invocations that trained) and the "
        "evaluation's; — where a part ran before the study recorded it.",
        "",
        "| setting | variant | seed | machine | device | train [min] | eval [min] |",
        "| --- | --- | ---: | --- | --- | ---: | ---: |",
    ]
    total = 0.0
    for setting, by_variant in wheres.items():
        for v in VARIANTS:
            for s, w in zip(seeds_by_setting[setting], by_variant[v.name], strict=True):
                parts = [*w.get("train", []), w.get("eval")]
                hosts = sorted({p["host"] for p in parts if p})
                devices = sorted({f"{p['devices']} × {p['device']}" for p in parts if p})
                train, ev = _minutes(w.get("train", [])), _minutes([w.get("eval")])
                total += (train or 0) + (ev or 0)
                cells = [", ".join(hosts) or "—", ", ".join(devices) or "—",
                         *("—" if m is None else f"{m:.1f}" for m in (train, ev))]  # fmt: skip
                lines.append(f"| {setting} | {v.name} | {s} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"The jobs' wall times add up to {_duration(total)}; this invocation of the study took "
        f"{_duration(wall_s / 60)} (jobs already done are not redone; jobs run side by side "
        "overlap).",
        "",
    ]
    return lines


def _unfinished_lines(unfinished) -> list[str]:
    """One line per setting and training seed: the variants still to run."""
    groups: dict[tuple[str, int], list[str]] = {}
    for setting, variant, seed in unfinished:
        groups.setdefault((setting, seed), []).append(variant)
    return [f"- `{s}`, training seed {seed}: {', '.join(vs)}" for (s, seed), vs in groups.items()]


def results_markdown(
    reports: dict[str, dict[str, list[dict]]],
    wheres: dict[str, dict[str, list[dict]]],
    seeds_by_setting: dict[str, list[int]],
    eval_seeds: int,
    overrides,
    wall_s: float,
    unfinished: Sequence[tuple[str, str, int]] = (),
) -> tuple[str, dict]:
    """RESULTS.md above the reading mark and its numbers, from setting -> variant -> each
    training seed's report.json (and where.json), over setting -> its training seeds; with
    `unfinished` (the jobs still to run, as (setting, variant, training seed)), a section
    that lists them."""
    first = next(iter(next(iter(reports.values())).values()))[0]
    lines = [
        "# Ablation study",
        "",
        "Written by `experiments/ablations/run.py` (`make ablations`). Each variant is a "
        "setting's named config plus one ablation config"
        + (f" and `{' '.join(overrides)}`" if overrides else "")
        + ", trained per training seed on the setting's "
        "demonstrations; the policy each run chose was evaluated in closed loop "
        f"(`eval --seeds {eval_seeds} --no-video`) on characters {first['characters']}, "
        "nominal and perturbed.",
        "",
        "Completion: every stroke covered over >= 80 % of its length within 2 mm, and <= 10 % "
        "of the ink farther than 3 mm from the reference (`calligrax/task/metrics.py`). A rate "
        "is of the episodes of every training seed together, with its 95 % Wilson interval; "
        "per seed, each seed's rate. Δ is the variant's rate minus the model's, the episodes "
        "paired by training seed, character, evaluation seed and condition; its 95 % interval "
        f"is a bootstrap of {study.BOOTSTRAP} draws that resamples the training seeds, then the "
        "episodes within each (`experiments/study.py`).",
        "",
        VERDICT_RULE,
        "",
    ]
    numbers: dict = {}
    for setting, by_variant in reports.items():
        section, numbers[setting] = setting_markdown(setting, by_variant, seeds_by_setting[setting])
        lines += section
    if unfinished:
        lines += [
            "## Not finished",
            "",
            f"{len(unfinished)} jobs are still to run. The tables above are of the finished "
            "ones: a setting over the training seeds whose every variant is finished.",
            "",
            *_unfinished_lines(unfinished),
            "",
        ]
    lines += where_markdown(wheres, seeds_by_setting, wall_s)
    lines += [
        "## Figures",
        "",
        "`figures/<setting>/<variant>_canvases.png`: the written characters of the setting's "
        "first training seed (top row nominal, then perturbed seeds; green frame = complete); "
        "`figures/<setting>/<variant>_xy.png`: its pen-down tip paths, closed loop (red) "
        "against the expert (blue).",
        "",
    ]
    return "\n".join(lines) + "\n", numbers


def write_results(path: Path, text: str) -> None:
    """Writes `text` to RESULTS.md, keeping everything below its reading mark."""
    reading = "\n"
    if path.is_file() and READING_MARK in path.read_text():
        reading = path.read_text().split(READING_MARK, 1)[1]
    io.write_text_atomic(path, text + READING_MARK + reading)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), help="named configs")
    parser.add_argument("--seeds-train", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--seeds", type=int, default=64, help="evaluation seeds per character")
    parser.add_argument("--jobs", type=int, default=1, help="jobs at once")
    parser.add_argument("--runs", type=Path, default=Path("runs/ablations"))
    parser.add_argument("--results", type=Path, default=HERE / "RESULTS.md")
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=[v.name for v in VARIANTS],
        default=[v.name for v in VARIANTS],
        help="run only these variants' jobs",
    )
    parser.add_argument("--report", action="store_true", help="run no job: write RESULTS.md")
    parser.add_argument("overrides", nargs="*", help="config overrides of every run, field=value")
    args = parser.parse_args()
    t0 = time.perf_counter()
    by_setting = {s: jobs(s, args.seeds_train, args.runs, args.overrides) for s in args.settings}
    every = [j for js in by_setting.values() for j in js.values()]
    todo = [] if args.report else [j for js in by_setting.values()
                                   for (name, _), j in js.items() if name in args.variants]  # fmt: skip
    try:
        done = study.run_jobs(todo, args.seeds, args.jobs, args.runs) if todo else {}
        done.update({j: study.finished(j, args.seeds) for j in every if j not in done})
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    complete = {
        setting: [s for s in args.seeds_train if all(done[js[v.name, s]] for v in VARIANTS)]
        for setting, js in by_setting.items()
    }
    seeds_by_setting = {setting: seeds for setting, seeds in complete.items() if seeds}
    unfinished = [(setting, name, s) for setting, js in by_setting.items()
                  for (name, s), j in js.items() if done[j] is None]  # fmt: skip
    if not seeds_by_setting:
        print(f"{'error: ' if args.report else ''}{args.results} not written: no training seed "
              f"has every variant finished in {args.runs} ({len(unfinished)} of {len(every)} "
              "jobs to run; `--variants` runs some of them)", file=sys.stderr)  # fmt: skip
        return 1 if args.report else 0
    reports, wheres = {}, {}
    for setting, seeds in seeds_by_setting.items():
        js = by_setting[setting]
        reports[setting] = {v.name: [done[js[v.name, s]] for s in seeds] for v in VARIANTS}
        wheres[setting] = {v.name: [study.where(js[v.name, s].run_dir) for s in seeds]
                           for v in VARIANTS}  # fmt: skip
        fig_dir = args.results.parent / "figures" / setting
        fig_dir.mkdir(parents=True, exist_ok=True)
        for v in VARIANTS:
            src = js[v.name, seeds[0]].run_dir / "eval" / "figures"
            for fig in ("canvases", "xy"):
                shutil.copyfile(src / f"{fig}.png", fig_dir / f"{v.name}_{fig}.png")
    text, numbers = results_markdown(
        reports, wheres, seeds_by_setting, args.seeds, args.overrides,
        time.perf_counter() - t0, unfinished,
    )  # fmt: skip
    write_results(args.results, text)
    io.write_json(args.runs / "ablations.json", {"seeds": args.seeds,
                  "seeds_train": seeds_by_setting, "overrides": args.overrides,
                  "numbers": numbers, "where": wheres,
                  "unfinished": [f"{s}/{v}/seed{n}" for s, v, n in unfinished]})  # fmt: skip
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
