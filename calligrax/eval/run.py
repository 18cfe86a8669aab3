"""Closed-loop evaluation of a trained policy across many perturbation seeds at once.

`evaluate` runs and scores an agent, `evaluate_checkpoint` a checkpoint's policy; the command
line is `calligrax.eval.__main__`.

The learned policy is the planner of the batched engine (`calligrax.world.engine.Engine`): each
control step it sees the rendered 64x64 image and the measured pen pose, predicts the next
pose, and IK executes it (mink's QP solved in the jitted rollout; `--ik mink` runs mink itself
on the host, the reference). Every character x N seeds x two conditions:

- `nominal`: perturbation scales 0 for every seed, i.e. the demonstrations' world: nominal
  lighting, poses and sheet, with the arm's own repeatability (the joint tracking noise,
  drawn per seed), so the N nominal episodes are N different episodes. The report counts
  the distinct final canvases of each condition (`distinct_canvases`).
- `perturbed`: seeds first_seed .. first_seed + N - 1 at `lighting_scale` and `pose_scale`
  (`calligrax.world.perturb`: light direction, intensity, colour and ambient; initial joints,
  paper placement, camera pose and joint tracking noise); `factors=NAME,...` (`--factor NAME`)
  perturbs only the named quantities (`perturb.FACTORS`), the others stay nominal, which is
  how `experiments/factors.py` traces failures to their cause.

Every character's 2N episodes run together (`calligrax.world.episodes.rollout`): sorted by
length and cut into rollouts of at most `--batch` episodes (default: every episode at once on
a GPU, up to 4096; on the CPU at most 128, of one length each: `episodes.length_groups`),
each padded with repeats so that every rollout has one shape and the engine compiles once;
an episode that is done stops inking. The
planner's parameters are arguments of the compiled step, so the checkpoints of one config
share one compilation. Episode length: the expert's nominal plan length x 1.25
(`EvalConfig.episode_factor`), as the policy may be slower than the expert.

Scores per episode (`calligrax.task.metrics`, thresholds `ScoreConfig`):

- canvas: the final ink under the writing box (`ink.box_image`) against KanjiVG:
  `completion`, per-stroke coverage, `chamfer_mm`, `iou`, `stray_fraction`. The writing box
  is where `glyphs.WritingBox` puts it, in the world frame, like the expert's plan; on a
  perturbed seed whose sheet was moved, the box is cut from the moved sheet at the same world
  place. So a character written where the expert would have written it scores as well as the
  expert, and `paper_offset_mm` (per episode) says how far the sheet was moved.
- trajectory: the measured tip path against the reference, which is the expert's *nominal*
  plan (`expert.plan` with the nominal style, from the home pose onto the nominal sheet;
  pen down where it commands the tip below the paper surface). `dtw_mm`: the DTW error
  between the pen-down points (closed loop: measured tip below the seed's own paper
  surface, which is where the ink is, the nominal height plus the seed's height offset).
  `first_departure_step`: the first control step from the expert's first pen-down step on
  at which the tip is farther than `ScoreConfig.leave_tol_mm` (5 mm) in x-y from the
  expert's tip at the same step (-1: never). The approach from the home pose is left out:
  on a perturbed seed the arm starts from other joints, several cm away, and would "depart"
  at step 0. A tip that stops being finite (a diverged simulation) counts as departed there,
  and only its finite part is scored (`finite` is False).

The distribution-shift gap: the run's report.json (written by `calligrax.train`) holds the
offline, teacher-forced next-pose errors per character; the report puts them next to the
closed-loop DTW errors. They are different quantities (a one-step prediction error on the
expert's own states vs the accumulated error of the policy's own path); the gap is the point.

The report, in `--out` (default `<run_dir>/eval-<timestamp>/`; an existing non-empty folder
is refused):

- `report.json`: every per-episode number and the aggregates (`metrics.aggregate`: means,
  medians, rates with 95% Wilson intervals). For a policy, each character's entry says
  whether it was among the training characters (`"training": "trained"` or `"unseen"`:
  `--characters` takes any KanjiVG character), and `summary_by_training` aggregates each
  group. Deterministic: the same checkpoint, options and seeds give the same bytes; no
  timestamps or wall times inside (those go to `timing.json`).
  NaN (e.g. the DTW of an episode that never put the pen down) is written as null.
- `REPORT.md`: completion rates with 95% Wilson intervals per character and condition, the
  other scores, and the distribution-shift table.
- `canvases/<5-hex-digit codepoint>/<nominal|perturbed>/<seed>.png`: every final writing
  box, 200x200 grey, ink dark on white, row 0 the character's top, column 0 its left.
- `figures/xy_<cp>.png`, `figures/xy.png`: pen-down x-y paths of closed-loop runs (red, a
  few seeds overlaid) against the expert's (blue), as the character reads, as in the
  paper's figures; `figures/canvases_<cp>.png`, `figures/canvases.png`: grids of the written
  characters across seeds (green frame: complete, red: not).
- `rollouts.mp4`: per character, the nominal episode and the first perturbed seeds, side by
  side with their writing boxes. Frames are re-rendered at 256x256 after the rollout
  (`render.render` with the policy camera's settings at video size) from the
  recorded joint positions, with the ink canvas rebuilt by the same brush (`ink.deposit_path`)
  from the recorded tip positions at the 20 Hz control rate (the rollout inks five samples
  per control step, so curves in the video are a little more polygonal); the last second
  holds the engine's own final canvas. Why not the 64x64 frames the policy saw: recording
  every frame of 2N seeds (`RolloutConfig.record_images`) costs B x T x 12 KiB of memory
  (about 1 GB for 128 seeds of 書) and a second compilation, and 64 px is too small to watch.
- `timing.json`: wall times: `rollout_s` (every rollout), `compile_s` (the part of it XLA
  spent tracing and compiling, or reading the persistent compilation cache), each
  rollout's `rollouts` entry, `scoring_s`, `figures_s`, `video_s` and `total_s`.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import calligrax
from calligrax import devices, io
from calligrax.errors import ConfigError
from calligrax.eval.agents import Agent, policy_agent
from calligrax.eval.checkpoints import load_policy, training_mark
from calligrax.eval.config import CONDITIONS, EvalConfig
from calligrax.eval.episodes import (
    EPISODE_INFO,
    episode_perturbations,
    nan_to_none,
    score_character,
)
from calligrax.eval.report import (
    character_figures,
    config_dict,
    read_offline,
    report_markdown,
    shift_table,
)
from calligrax.eval.video import write_video
from calligrax.task import glyphs, metrics
from calligrax.viz import figures
from calligrax.world import engine as world_engine
from calligrax.world import episodes, scene


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """What `evaluate` returns: the report (as in report.json), the timings and the folder."""

    report: dict
    timing: dict
    out_dir: Path


# --------------------------------------------------------------------------------------------
# The report folder.


OUT_HINT = "choose a new folder (reports are never overwritten)"


def prepare_out_dir(out: str | Path) -> Path:
    """Checks, changing nothing, that the report folder may be written (`ConfigError` if not)."""
    return io.check_output_dir(out, "--out", "eval", OUT_HINT)


# --------------------------------------------------------------------------------------------
# The evaluation.


def summarize(per_char: dict, chars: Sequence[str]) -> dict:
    """Per condition, `metrics.aggregate` over every episode of `chars`."""
    return {
        cond: metrics.aggregate(
            [
                {k: v for k, v in e.items() if k not in EPISODE_INFO}
                for c in chars
                for e in per_char[c][cond]["episodes"]
            ]
        )
        for cond in CONDITIONS
    }


def training_summaries(per_char: dict, chars: Sequence[str], trained: str | None) -> dict:
    """{"summary_by_training": {"trained" | "unseen": `summarize` of those characters}} for
    the groups that have characters; {} without `trained`."""
    if trained is None:
        return {}
    groups = {}
    for mark in ("trained", "unseen"):
        members = [c for c in chars if training_mark(c, trained) == mark]
        if members:
            groups[mark] = {"characters": "".join(members), **summarize(per_char, members)}
    return {"summary_by_training": groups}


def evaluate(
    engine: world_engine.Engine,
    agent: Agent,
    characters: str,
    cfg: EvalConfig,
    out_dir: str | Path,
    source: dict | None = None,
    offline: dict | None = None,
    progress: bool = True,
    trained: str | None = None,
) -> EvalResult:
    """Runs and scores every character x seed x condition and writes the report folder.

    Args:
      engine: the batched engine (its render size must fit the agent's planner).
      agent: the planner to evaluate and its initial state (`policy_agent`, `expert_agent`).
      characters: the characters, one string.
      cfg: seeds, conditions, episode length, outputs.
      out_dir: the report folder (created; refused when non-empty).
      source: what is evaluated (checkpoint path, step, ...), copied into report.json.
      offline: the run's offline errors (`read_offline`), for the distribution-shift table.
      progress: show progress bars.
      trained: the characters the agent was trained on (None: none, e.g. the expert); each
        character's entry is then marked "training": "trained" or "unseen", and the report
        summarizes each group (`summary_by_training`).

    Returns:
      The `EvalResult` (report.json's content, timing.json's content, the folder).

    Raises:
      ConfigError: bad config or out folder; UnknownCharacterError: a character KanjiVG lacks.
    """
    t_start = time.perf_counter()
    chars = list(dict.fromkeys(characters))
    if not chars:
        raise ConfigError("no characters to evaluate: give one or more, e.g. 一人")
    glyph_of = {c: glyphs.load_glyph(c) for c in chars}  # fails early on an unknown character
    out = Path(out_dir)
    main = devices.is_main()  # with several processes, process 0 scores and writes
    shares = out.parent / f".{out.name}.shares"  # the processes' episodes, for process 0
    if main:
        shutil.rmtree(shares, ignore_errors=True)  # before the claim the others wait for
        lock = io.claim_dir(out, "--out", "eval", OUT_HINT)  # before any rollout
    else:
        lock = None
        devices.wait_for(out, "process 0's report folder")
    try:
        mj_model = engine.model
        n = cfg.seeds
        seeds = list(range(cfg.first_seed, cfg.first_seed + n))
        pert_2N = episode_perturbations(engine, cfg)
        paper_offset_Bx3, paper_xy_Bx2, paper_z_B = engine.paper_places(pert_2N)
        video_idx = [0, *range(n, n + min(cfg.video_seeds, n))]
        video_labels = ["nominal", *(f"perturbed seed {s}" for s in seeds[: len(video_idx) - 1])]
        reference_of = {c: episodes.reference_plan(mj_model, glyph_of[c], cfg.box) for c in chars}
        steps_of = {
            c: episodes.episode_steps(reference_of[c], cfg.episode_factor, cfg.max_steps)
            for c in chars
        }

        # Every character's 2N episodes in one batch, character by character (docs/decisions.md#one-rollout).
        chars_B = [c for c in chars for _ in range(2 * n)]
        steps_B = [steps_of[c] for c in chars_B]
        pert_B = jax.tree.map(lambda x: jnp.concatenate([x] * len(chars)), pert_2N)
        groups = episodes.rollout_groups(steps_B, cfg.batch)
        if progress:
            print(
                f"{len(chars_B)} episodes of {len(chars)} character(s), {min(steps_B)}-"
                f"{max(steps_B)} control steps, in {len(groups)} rollout(s) of {len(groups[0])}",
                file=sys.stderr,
            )
        timing: dict[str, Any] = {"device": str(jax.devices()[0].device_kind)}
        compiled0 = devices.compile_seconds()
        t0 = time.perf_counter()
        done = episodes.rollout(
            engine, agent.planner, agent.initial_state(chars_B), pert_B, steps_B, cfg.batch,
            progress, shares,
        )  # fmt: skip
        timing["rollout_s"] = time.perf_counter() - t0
        timing["compile_s"] = devices.compile_seconds() - compiled0
        if done is not None:
            timing["rollouts"] = done.timing
        per_char: dict[str, dict] = {}
        plots: dict[str, list[np.ndarray]] = {c: [] for c in CONDITIONS}
        grid_rows: list[np.ndarray] = []
        video_parts = []
        t_score = t_fig = 0.0

        for ci, char in enumerate(chars if main else ()):
            glyph, reference, n_steps = glyph_of[char], reference_of[char], steps_of[char]
            rows = slice(ci * 2 * n, (ci + 1) * 2 * n)
            tip_BxTx3 = done.rollout.pose_BxTx7[rows, :n_steps, :3]
            canvas_BxHxW = done.rollout.canvas_BxHxW[rows]

            t0 = time.perf_counter()
            entry, boxes = score_character(
                out, glyph, reference, n_steps, tip_BxTx3, canvas_BxHxW,
                (paper_offset_Bx3, paper_xy_Bx2, paper_z_B), engine.cfg.ink, cfg,
            )  # fmt: skip
            if trained is not None:
                entry = {"training": training_mark(char, trained), **entry}
            per_char[char] = entry
            t_score += time.perf_counter() - t0

            t0 = time.perf_counter()
            plot_row, grid_row = character_figures(
                out, char, glyph, reference, entry, tip_BxTx3, paper_z_B, boxes, cfg, n
            )
            for ci_, cond in enumerate(CONDITIONS):
                plots[cond].append(plot_row[ci_])
            grid_rows.append(grid_row)
            t_fig += time.perf_counter() - t0
            if cfg.video:
                joints_BxTx8 = np.concatenate(
                    [done.rollout.qpos_BxTx7[rows, :n_steps],
                     done.rollout.compression_BxT[rows, :n_steps, None]], -1,
                )  # fmt: skip
                video_parts.append(
                    (
                        char,
                        jax.tree.map(lambda x: x[np.asarray(video_idx)], pert_2N),
                        joints_BxTx8[video_idx],
                        canvas_BxHxW[video_idx],
                        paper_xy_Bx2[video_idx],
                    )
                )

        if not main:  # stays until process 0 has written (jax.distributed's shutdown waits)
            devices.wait_for(out / "report.json", "process 0's report")
            return EvalResult(report={}, timing=timing, out_dir=out)
        shutil.rmtree(shares, ignore_errors=True)
        t0 = time.perf_counter()
        figures.save_png(
            out / "figures" / "xy.png",
            figures.vstack([figures.hstack(plots[c], pad=6) for c in CONDITIONS], pad=6),
        )
        figures.save_png(out / "figures" / "canvases.png", figures.vstack(grid_rows, pad=6))
        t_fig += time.perf_counter() - t0

        t0 = time.perf_counter()
        if cfg.video:
            write_video(out / "rollouts.mp4", engine, cfg, video_parts, video_labels)
            timing["video_s"] = time.perf_counter() - t0

        report = nan_to_none(
            {
                "calligrax_version": calligrax.__version__,
                "agent": agent.name,
                "source": source or {},
                "characters": "".join(chars),
                "seeds": seeds,
                "conditions": {
                    "nominal": {"lighting_scale": 0.0, "pose_scale": 0.0},
                    "perturbed": {
                        "lighting_scale": float(cfg.lighting_scale),
                        "pose_scale": float(cfg.pose_scale),
                        "factors": list(cfg.factors),
                    },
                },
                "config": config_dict(cfg),
                "rules": agent.rules,
                "rollout": {
                    "control_hz": engine.cfg.control_hz,
                    "image_size": [engine.cfg.render.height, engine.cfg.render.width],
                    "ik": engine.cfg.ik_backend,
                    "batch": len(groups[0]),
                    "rollouts": len(groups),
                },
                "summary": summarize(per_char, chars),
                **training_summaries(per_char, chars, trained),
                "distribution_shift": shift_table(chars, per_char, offline),
                "per_character": per_char,
            }
        )
        io.write_json(out / "report.json", report)
        io.write_text_atomic(out / "REPORT.md", report_markdown(report, offline))
        timing.update(scoring_s=t_score, figures_s=t_fig, total_s=time.perf_counter() - t_start)
        io.write_json(out / "timing.json", timing)
        return EvalResult(report=report, timing=timing, out_dir=out)
    except BaseException:
        if lock is not None:
            lock.abandon()  # an evaluation stopped before its report leaves no folder
        raise
    finally:
        if lock is not None:
            lock.release()


def evaluate_checkpoint(
    path: str | Path,
    cfg: EvalConfig = EvalConfig(),
    characters: str | None = None,
    out: str | Path | None = None,
    engine: world_engine.Engine | None = None,
    progress: bool = True,
    ik: str = "graph",
) -> EvalResult:
    """Loads a checkpoint, checks it against the engine, and `evaluate`s its policy.

    Args:
      path: a run folder (its chosen checkpoint, else its newest: `checkpoint.resolve_policy`),
        `<run>/latest`, `<run>/best` or a ckpt_* folder.
      cfg: the evaluation config; its `rules` (None: the checkpoint's own, `TrainConfig.rules`)
        are the planner's hand rules (`checkpoints.eval_config` sets `rules.FIELD=VALUE` over
        the checkpoint's).
      characters: the characters, any KanjiVG covers (None: all it was trained on); the
        report marks each as trained or unseen.
      out: the report folder (default `<run_dir>/eval-<timestamp>`).
      engine: a prebuilt engine (default: the scene with `checkpoints.default_rollout`, the
        demonstrations' 64x64 camera).
      progress: show progress bars.
      ik: the engine's IK backend (`RolloutConfig.ik_backend`) when no engine is given.

    Raises:
      CheckpointError: a missing, corrupt or mismatched checkpoint.
      UnknownCharacterError: a character KanjiVG lacks.
    """
    ckpt, chars, rollout_cfg = load_policy(path, characters, engine, ik)
    run_dir = ckpt.path.parent
    out = Path(out) if out is not None else run_dir / f"eval-{io.timestamp()}"
    if devices.is_main():
        prepare_out_dir(out)  # refuse before the engine is built
    engine = engine or world_engine.Engine(scene.load_model(), rollout_cfg)
    agent = policy_agent(
        ckpt.policy_params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, chars,
        ckpt.config.rules if cfg.rules is None else cfg.rules,
    )  # fmt: skip
    source = {
        "path": str(ckpt.path),
        "step": ckpt.step,
        "run_dir": str(run_dir),
        "config_name": ckpt.config.name,
        "trained_characters": ckpt.config.data.characters,
    }
    offline = read_offline(run_dir)
    trained = ckpt.config.data.characters
    return evaluate(engine, agent, chars, cfg, out, source, offline, progress, trained)
