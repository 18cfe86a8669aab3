"""REPORT.md, the figures and the distribution-shift table of an evaluation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from calligrax.eval.config import CONDITIONS, EvalConfig
from calligrax.task import glyphs
from calligrax.viz import figures


def read_offline(run_dir: Path) -> dict | None:
    """The offline (teacher-forced) part of a run's report.json, with its step; None if absent."""
    path = Path(run_dir) / "report.json"
    try:
        report = json.loads(path.read_text())
        return {"source": str(path), "step": report.get("step"), **report["offline"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def config_dict(cfg: EvalConfig) -> dict:
    """report.json's "config": `cfg` but its rules (the report's "rules" holds those it ran)."""
    d = dataclasses.asdict(cfg)
    del d["rules"]
    d["box"] = {"center_xy": list(cfg.box.center_xy), "size_m": cfg.box.size}
    return d


def shift_table(chars: list[str], per_char: dict, offline: dict | None) -> dict:
    rows = {}
    for c in chars:
        row: dict[str, Any] = {}
        for split in ("val", "train"):
            o = (offline or {}).get(split, {}).get(c)
            if o:
                row[f"offline_{split}_trans_rmse_mm"] = o.get("trans_rmse_mm")
                row[f"offline_{split}_hold_rmse_mm"] = o.get("hold_rmse_mm")
        for cond in CONDITIONS:
            s = per_char[c][cond]["summary"]
            row[f"closed_loop_{cond}_dtw_mm_mean"] = s.get("dtw_mm_mean")
            row[f"closed_loop_{cond}_dtw_mm_median"] = s.get("dtw_mm_median")
        rows[c] = row
    if offline:
        rows["offline_source"] = {"report": offline.get("source"), "step": offline.get("step")}
    return rows


def character_figures(out, char, glyph, reference, entry, tip_BxTx3, paper_z_B, boxes, cfg, n):
    """Writes figures/xy_<cp>.png and figures/canvases_<cp>.png; returns their panels."""
    cp = entry["codepoint"]
    panels = []
    for ci, cond in enumerate(CONDITIONS):
        count = 1 if cond == "nominal" else min(cfg.plot_seeds, n)
        runs = []
        for k in range(count):
            tip = tip_BxTx3[ci * n + k].astype(np.float64)
            ok = np.isfinite(tip).all(axis=1)
            tip = tip[: np.argmin(ok) if not ok.all() else len(tip)]
            runs.append((tip[:, :2], tip[:, 2] < paper_z_B[ci * n + k]))
        label = "nominal" if cond == "nominal" else f"perturbed, {count} seeds"
        panels.append(
            figures.xy_plot(
                reference.pose_Tx7[:, :2],
                reference.pen_down_T,
                runs,
                cfg.box,
                300,
                f"U+{ord(char):04X} {label}",
                reference=glyph,
            )  # fmt: skip
        )
    figures.save_png(out / "figures" / f"xy_{cp}.png", figures.hstack(panels, pad=6))

    tile_px = 140
    width_units = cfg.score.reference_width_mm / (1e3 * cfg.box.size) * glyphs.KANJIVG_SIZE
    ref_img = glyphs.render_reference(glyph, 200, width_units)
    tiles, labels, frames = [figures.resize(ref_img, tile_px)], ["reference"], [None]
    shown = [(0, "nominal")] + [
        (k, f"seed {entry['perturbed']['episodes'][k]['seed']}")
        for k in range(min(cfg.grid_seeds, n))
    ]
    for j, (k, text) in enumerate(shown):
        cond = "nominal" if j == 0 else "perturbed"
        b = (0 if cond == "nominal" else n) + k
        done = entry[cond]["episodes"][k]["completion"]
        tiles.append(figures.resize(boxes[b], tile_px))
        labels.append(f"{text} {'ok' if done else 'fail'}")
        frames.append(figures.OK_RGB if done else figures.FAIL_RGB)
    per_row = 8
    figures.save_png(
        out / "figures" / f"canvases_{cp}.png",
        figures.grid(tiles, cols=per_row, labels=labels, frames=frames),
    )
    # The overview keeps one row per character: the first `per_row` tiles.
    first = slice(0, per_row)
    row = figures.grid(tiles[first], cols=per_row, labels=labels[first], frames=frames[first])
    row = figures.caption(row, f"U+{ord(char):04X}")
    return panels, row


def report_markdown(report: dict, offline: dict | None = None) -> str:
    """REPORT.md from report.json's content."""
    src = report["source"]
    if src.get("path"):
        what = f"Policy of checkpoint `{src['path']}` (step {src.get('step')})"
    else:
        what = f"The {report['agent']} (replay of its nominal plan, pressing by feel)"
    pert = report["conditions"]["perturbed"]
    seeds = report["seeds"]
    lines = [
        "# Closed-loop evaluation",
        "",
        f"{what}. Characters {report['characters']}, "
        f"{len(seeds)} seeds ({seeds[0]}..{seeds[-1]}) x 2 conditions: `nominal` (scales 0) and "
        f"`perturbed` (lighting scale {pert['lighting_scale']}, pose scale {pert['pose_scale']}). "
        f"{report['rollout']['batch']} episodes per batched rollout, "
        f"{report['rollout']['image_size'][0]}x{report['rollout']['image_size'][1]} camera, "
        f"{report['rollout']['control_hz']:g} Hz.",
        "",
        "The nominal condition keeps the arm's own repeatability: each seed draws its joint "
        "tracking noise (`calligrax.world.perturb`), so its episodes are different episodes; "
        "the table says how many distinct canvases each condition wrote.",
        "",
        "Canvas scores use the writing box at its world place (where the expert writes), cut "
        "from the seed's possibly moved sheet. Trajectory scores compare the measured tip "
        "with the expert's nominal plan; the closed loop's pen is down where the tip is below "
        "the seed's paper surface. Definitions: `calligrax/eval/episodes.py`, "
        "`calligrax/task/metrics.py`.",
        "",
        "## Completion and scores",
        "",
        "Completion: every stroke covered and little stray ink (`calligrax.task.metrics`). Means over "
        "episodes; DTW: pen-down tip path against the expert's nominal plan; departed: the tip "
        f"left the expert's by > {report['config']['score']['leave_tol_mm']:g} mm (x-y, same "
        "step, from the expert's first pen-down step on).",
        "",
    ]
    # A policy's report marks each character trained or unseen (`evaluate`'s `trained`).
    groups = report.get("summary_by_training")
    marked = groups is not None
    if marked:
        lines += [
            "Training: whether the policy was trained on the character (`trained`) or never "
            "saw it (`unseen`).",
            "",
        ]
    lines += [
        "| character | " + ("training | " if marked else "") + "condition | completed | rate | "
        "95% Wilson CI | strokes covered | Chamfer [mm] | IoU | stray | DTW [mm] | departed | "
        "median first departure [step] |",
        "| --- | " + ("--- | " if marked else "") + "--- | ---: | ---: | --- | ---: | ---: | "
        "---: | ---: | ---: | ---: | ---: |",
    ]

    def f(value, fmt):
        return "n/a" if value is None else format(value, fmt)

    for c, entry in report["per_character"].items():
        mark = f"{entry['training']} | " if marked else ""
        for cond in CONDITIONS:
            s = entry[cond]["summary"]
            k = sum(e["completion"] for e in entry[cond]["episodes"])
            lo, hi = s["completion_ci95"]
            note = f" ({entry[cond]['distinct_canvases']} distinct canvases)"
            lines.append(
                f"| {c} (U+{ord(c):04X}) | {mark}{cond}{note} | {k}/{s['n']} | "
                f"{s['completion_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | "
                f"{f(s.get('strokes_covered_mean'), '.2f')}/{entry['strokes']} | "
                f"{f(s.get('chamfer_mm_mean'), '.2f')} | {f(s.get('iou_mean'), '.3f')} | "
                f"{f(s.get('stray_fraction_mean'), '.3f')} | {f(s.get('dtw_mm_mean'), '.2f')} | "
                f"{f(s.get('departed_rate'), '.2f')} | "
                f"{f(s.get('first_departure_step_median'), '.0f')} |"
            )
    totals = [("all", "/".join(groups) if marked else None, report["summary"])]
    if marked and len(groups) > 1:
        totals += [(f"all {g}", g, groups[g]) for g in groups]
    for name, group, summary in totals:
        mark = "" if group is None else f"{group} | "
        for cond in CONDITIONS:
            s = summary[cond]
            lo, hi = s["completion_ci95"]
            lines.append(
                f"| {name} | {mark}{cond} | {round(s['completion_rate'] * s['n'])}/{s['n']} | "
                f"{s['completion_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | | "
                f"{f(s.get('chamfer_mm_mean'), '.2f')} | {f(s.get('iou_mean'), '.3f')} | "
                f"{f(s.get('stray_fraction_mean'), '.3f')} | {f(s.get('dtw_mm_mean'), '.2f')} | "
                f"{f(s.get('departed_rate'), '.2f')} | |"
            )
    lines += [
        "",
        "## Distribution shift: offline vs closed loop",
        "",
    ]
    shift = report["distribution_shift"]
    if offline:
        lines += [
            f"Offline: teacher-forced next-pose translation RMSE on the validation "
            f"demonstrations, from `{offline.get('source')}` (step {offline.get('step')}); "
            "hold: predicting no motion, for scale. Closed loop: mean DTW of the policy's own "
            "pen-down path against the expert's.",
            "",
        ]
    else:
        lines += ["No offline numbers (no report.json in the run folder).", ""]
    lines += [
        "| character | offline val RMSE [mm] | offline hold RMSE [mm] | closed-loop DTW "
        "nominal [mm] | closed-loop DTW perturbed [mm] |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for c in report["per_character"]:
        r = shift[c]
        lines.append(
            f"| {c} | {f(r.get('offline_val_trans_rmse_mm'), '.2f')} | "
            f"{f(r.get('offline_val_hold_rmse_mm'), '.2f')} | "
            f"{f(r.get('closed_loop_nominal_dtw_mm_mean'), '.2f')} | "
            f"{f(r.get('closed_loop_perturbed_dtw_mm_mean'), '.2f')} |"
        )
    lines += [
        "",
        "## Files",
        "",
        "- `report.json`: every per-episode number and the aggregates; `timing.json`: wall times.",
        "- `canvases/<codepoint>/<condition>/<seed>.png`: the final writing boxes (200x200, "
        "ink dark on white, as the character reads).",
        "- `figures/xy.png`, `figures/xy_<codepoint>.png`: pen-down tip paths, closed loop (red) "
        "against the expert (blue); `figures/canvases.png`, `figures/canvases_<codepoint>.png`: "
        "written characters across seeds (green frame: complete).",
        "- `rollouts.mp4` (if written): the nominal episode and the first perturbed seeds, "
        "re-rendered at video size.",
        "",
        glyphs.KANJIVG_ATTRIBUTION,
        "",
    ]
    return "\n".join(lines)
