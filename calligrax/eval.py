"""Closed-loop evaluation of a trained policy across many perturbation seeds at once.

    python -m calligrax.eval [--checkpoint RUN_OR_CKPT] [--characters 一人] [--seeds 64]
                             [--first-seed 0] [--lighting-scale 1.0] [--pose-scale 1.0]
                             [--batch N] [--out DIR] [--no-video] [--expert]

The learned policy is the planner of the batched engine (`calligrax.sim.Engine`): each
control step it sees the rendered 64x64 image and the measured pen pose, predicts the next
pose, and mink IK executes it. Every character x N seeds x two conditions:

- `nominal`: perturbation scales 0 for every seed, i.e. exactly the demonstrations' world.
  The engine is deterministic and at scale 0 a seed changes nothing, so the N nominal
  episodes of a character are N copies of one episode: their completion is 0/N or N/N and
  its "interval" describes no randomness. The report says whether the copies came out
  bit-identical (`nominal_identical`).
- `perturbed`: seeds first_seed .. first_seed + N - 1 at `lighting_scale` and `pose_scale`
  (`calligrax.perturb`: light direction, intensity, colour and ambient; initial joints,
  paper placement, camera pose and joint tracking noise).

All 2N episodes of one character run as one batched rollout (`--batch` caps the rollout
size; the last rollout is padded with repeats of its last episode so that every rollout has
the same shape and the engine compiles once). One planner is built per checkpoint and reused,
since the engine caches its compiled functions per planner object. Episode length: the
expert's nominal plan length x 1.25 (`EvalConfig.episode_factor`), as the policy may be
slower than the expert.

Scores per episode (`calligrax.metrics`, thresholds `ScoreConfig`):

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
  medians, rates with 95% Wilson intervals). Deterministic: the same checkpoint, options and
  seeds give the same bytes; no timestamps or wall times inside (those go to `timing.json`).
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
  (`render.render_video_frame`, the policy camera's settings at video size) from the
  recorded joint positions, with the ink canvas rebuilt by the same brush (`ink.deposit_path`)
  from the recorded tip positions at the 20 Hz control rate (the rollout inks five samples
  per control step, so curves in the video are a little more polygonal); the last second
  holds the engine's own final canvas. Why not the 64x64 frames the policy saw: recording
  every frame of 2N seeds (`RolloutConfig.record_images`) costs B x T x 12 KiB of memory
  (about 1 GB for 128 seeds of 書) and a second compilation, and 64 px is too small to watch.
- `timing.json`: wall times of the rollouts (the first includes compilation), scoring,
  figures and video.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import sys
import time
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

import calligrax
from calligrax import (
    cell,
    checkpoint,
    cli,
    expert,
    figures,
    glyphs,
    ink,
    metrics,
    model,
    normalize,
    perturb,
    policy,
    recordings,
    render,
    scene,
    sim,
    strokes,
)
from calligrax.errors import CheckpointError, ConfigError

CONDITIONS = ("nominal", "perturbed")
RUNS_DIR = Path("runs")
DEFAULT_CHARACTERS = "一人あ永書"  # for --expert (a checkpoint brings its own)

# Per-episode fields of report.json that are not scores (left out of the aggregates).
_EPISODE_INFO = ("seed", "canvas", "paper_offset_mm")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate and how.

    Attributes:
      seeds: N, perturbation seeds per character (and nominal copies).
      first_seed: the first perturbation seed.
      lighting_scale: scale of the lighting perturbation of the `perturbed` condition.
      pose_scale: scale of the pose perturbation of the `perturbed` condition.
      batch: the most episodes per rollout (None: all 2N of a character at once).
      episode_factor: episode length / the expert's nominal plan length.
      max_steps: cap on the episode length in control steps (None: none; smoke tests).
      box: the writing box.
      score: score thresholds.
      plot_seeds: perturbed seeds overlaid in each x-y plot.
      grid_seeds: perturbed seeds shown in each canvas grid.
      video: write rollouts.mp4.
      video_seeds: perturbed seeds in the video beside the nominal episode.
      video_size: side of the re-rendered video frames, px.
      video_hold_s: how long the video holds each character's final canvas, s.
    """

    seeds: int = 64
    first_seed: int = 0
    lighting_scale: float = 1.0
    pose_scale: float = 1.0
    batch: int | None = None
    episode_factor: float = 1.25
    max_steps: int | None = None
    box: glyphs.WritingBox = glyphs.WritingBox()
    score: metrics.ScoreConfig = metrics.ScoreConfig()
    plot_seeds: int = 8
    grid_seeds: int = 15
    video: bool = True
    video_seeds: int = 1
    video_size: int = 256
    video_hold_s: float = 1.0

    def __post_init__(self):
        perturb.PerturbConfig(self.lighting_scale, self.pose_scale)  # validates the scales
        for name, low in (("seeds", 1), ("first_seed", 0), ("plot_seeds", 1), ("grid_seeds", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"EvalConfig.{name}={value!r}: must be an integer >= {low}")
        if self.first_seed + self.seeds > 2**31:
            raise ConfigError(
                f"seeds {self.first_seed}..{self.first_seed + self.seeds - 1} exceed 2^31 - 1"
            )
        if self.batch is not None and self.batch < 1:
            raise ConfigError(f"EvalConfig.batch={self.batch}: must be >= 1 (or None: no cap)")
        if not self.episode_factor > 0:
            raise ConfigError(f"EvalConfig.episode_factor={self.episode_factor}: must be > 0")
        if self.max_steps is not None and self.max_steps < 2:
            raise ConfigError(f"EvalConfig.max_steps={self.max_steps}: must be >= 2 (or None)")
        if self.video_seeds < 0 or self.video_size < 16 or self.video_size % 2:
            raise ConfigError(
                f"EvalConfig.video_seeds={self.video_seeds} must be >= 0 and video_size="
                f"{self.video_size} an even number >= 16"
            )
        if not self.video_hold_s >= 0:
            raise ConfigError(f"EvalConfig.video_hold_s={self.video_hold_s}: must be >= 0")


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """Something the engine can run: a planner and its batched initial state.

    Attributes:
      name: what it is ("policy", "expert").
      planner: the per-seed planner (`calligrax.sim` module docstring); reused across rollouts.
      initial_state: (character, batch size B) -> the planner state with a leading axis B.
    """

    name: str
    planner: sim.Planner
    initial_state: Callable[[str, int], Any]


def policy_agent(
    params: Any,
    model_cfg: model.ModelConfig,
    norm: normalize.Normalization,
    control_hz: float,
    characters: Sequence[str] = (),
) -> Agent:
    """The learned policy as an `Agent` (one planner, closed over the parameters).

    A stroke-guided policy's guide stacks are padded to the most strokes among `characters`
    (+ 1 blank), so that every character's rollout has the same state shapes and the engine
    compiles once; a character with more strokes than that gets its own, larger stack
    (`policy.guide_stack`).
    """
    planner = policy.make_planner(params, model_cfg, norm, control_hz)
    slots = strokes.guide_slots(characters, model_cfg.stroke_guide) if characters else None

    def initial_state(char: str, batch: int) -> policy.PlannerState:
        stacks = policy.guide_stack(model_cfg, char, slots)
        return policy.initial_state(
            model_cfg, *(np.broadcast_to(a, (batch, *a.shape)) for a in stacks)
        )

    return Agent("policy", planner, initial_state)


def expert_reference(mj_model, glyph: glyphs.Glyph, box: glyphs.WritingBox) -> expert.Plan:
    """The expert's nominal plan of `glyph` from the home pose onto the nominal sheet."""
    return expert.plan(
        glyph, box, start_tip_3=cell.home_tip(mj_model), paper_z=cell.paper_z(mj_model)
    )


def expert_agent(mj_model, box: glyphs.WritingBox = glyphs.WritingBox()) -> Agent:
    """The scripted expert replaying its nominal plan open loop (a baseline, and for tests)."""
    plans: dict[str, expert.Plan] = {}

    def initial_state(char: str, batch: int) -> dict:
        if char not in plans:
            plans[char] = expert_reference(mj_model, glyphs.load_glyph(char), box)
        pose = plans[char].pose_Tx7.astype(np.float32)
        return {"plan_Tx7": jnp.asarray(np.broadcast_to(pose, (batch, *pose.shape)))}

    return Agent("expert", sim.expert_planner, initial_state)


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """What `evaluate` returns: the report (as in report.json), the timings and the folder."""

    report: dict
    timing: dict
    out_dir: Path


# --------------------------------------------------------------------------------------------
# Checkpoints and folders.


def latest_run(runs_dir: str | Path = RUNS_DIR) -> Path:
    """The run folder under `runs_dir` whose newest complete checkpoint was written last.

    Raises:
      CheckpointError: no run folder there holds a complete checkpoint.
    """
    runs_dir = Path(runs_dir)
    found = []
    if runs_dir.is_dir():
        for run in runs_dir.iterdir():
            ckpts = checkpoint.list_checkpoints(run) if run.is_dir() else []
            if ckpts:
                found.append(((ckpts[-1] / checkpoint.META_FILE).stat().st_mtime, run.name, run))
    if not found:
        raise CheckpointError(
            f"no checkpoint under {runs_dir}/: run `make train` first, or pass --checkpoint"
        )
    return max(found)[2]


def check_compatible(
    config: Any, render_cfg: render.RenderConfig, characters: str | None, where: Any
) -> str:
    """Checks a checkpoint's training config against the evaluation; returns the characters.

    Args:
      config: the checkpoint's `train.TrainConfig`.
      render_cfg: the engine's camera settings (`RolloutConfig.render`).
      characters: the characters to evaluate (None: all the checkpoint was trained on).
      where: the checkpoint path, for messages.

    Raises:
      CheckpointError: the policy sees images of another size than the engine renders, or a
        requested character is not one it was trained on.
    """
    model_cfg = getattr(config, "model", None)
    trained = getattr(getattr(config, "data", None), "characters", None)
    if not isinstance(model_cfg, model.ModelConfig) or not isinstance(trained, str):
        raise CheckpointError(
            f"checkpoint {where}: its config has no model and data.characters sections; "
            "pass a checkpoint of `python -m calligrax.train`"
        )
    size = model_cfg.image_size
    if (render_cfg.height, render_cfg.width) != (size, size):
        raise CheckpointError(
            f"checkpoint {where} sees {size}x{size} camera images (model.image_size={size}) but "
            f"the evaluation camera renders {render_cfg.height}x{render_cfg.width} (the "
            "demonstrations' size): evaluate a policy trained on those images"
        )
    if characters is None:
        return trained
    if not characters:
        raise ConfigError("--characters is empty: give one or more characters, e.g. 一人")
    unknown = [c for c in dict.fromkeys(characters) if c not in trained]
    if unknown:
        raise CheckpointError(
            f"checkpoint {where} was trained on {trained!r}, not on {''.join(unknown)!r}: "
            f"choose --characters among {trained!r}"
        )
    return "".join(dict.fromkeys(characters))


def prepare_out_dir(out: str | Path) -> Path:
    """Creates the report folder; refuses one that exists and is not empty.

    Raises:
      ConfigError: `out` is a file or a non-empty folder.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise ConfigError(
            f"--out {out} exists and is not empty: choose a new folder (reports are never "
            "overwritten)"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


def _timestamp() -> str:
    return datetime.datetime.now().strftime("%Y%m%d-%H%M%S")


def read_offline(run_dir: Path) -> dict | None:
    """The offline (teacher-forced) part of a run's report.json, with its step; None if absent."""
    path = Path(run_dir) / "report.json"
    try:
        report = json.loads(path.read_text())
        return {"source": str(path), "step": report.get("step"), **report["offline"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


# --------------------------------------------------------------------------------------------
# Scoring.


def _nan_to_none(obj: Any) -> Any:
    """JSON-ready: NaN -> None, tuples -> lists, NumPy scalars -> Python."""
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return None if math.isnan(obj) else float(obj)
    return obj


def score_episode(
    tip_Tx3: np.ndarray,
    box_image_NxN: np.ndarray,
    glyph: glyphs.Glyph,
    reference: expert.Plan,
    paper_z: float,
    cfg: EvalConfig,
) -> dict:
    """The canvas and trajectory scores of one episode (definitions in the module docstring).

    Args:
      tip_Tx3: measured tip position per control step, world m (row 0: the initial state).
      box_image_NxN: the final writing box, uint8, 255 paper, 0 ink (`ink.box_image`).
      glyph: the character.
      reference: the expert's nominal plan (its tip and pen-down flags per control step).
      paper_z: world height of this episode's paper surface, m.
      cfg: the evaluation config (box size, thresholds).

    Returns:
      `metrics.score_canvas`'s fields, `dtw_mm`, `first_departure_step`, `departed`,
      `finite` (the whole tip path is finite) and `pen_down_steps`.
    """
    scores = metrics.score_canvas(box_image_NxN, glyph, cfg.box.size, cfg.score)
    tip = np.asarray(tip_Tx3, np.float64)
    bad = np.nonzero(~np.isfinite(tip).all(axis=1))[0]
    n_ok = int(bad[0]) if len(bad) else len(tip)
    tip_xy, down = tip[:n_ok, :2], tip[:n_ok, 2] < paper_z
    expert_xy = reference.pose_Tx7[:, :2]
    expert_down = reference.pen_down_T
    if n_ok and down.any() and expert_down.any():
        dtw = metrics.dtw_mm(tip_xy[down], expert_xy[expert_down])
    else:
        dtw = math.nan
    # Departure counts from the expert's first pen-down step (the approach is left out).
    t0 = int(np.argmax(expert_down)) if expert_down.any() else 0
    departure = -1
    if n_ok > t0:
        step = metrics.first_departure_step(
            tip_xy[t0:], expert_xy[t0:], cfg.score.leave_tol_mm / 1e3
        )
        departure = step + t0 if step >= 0 else -1
    if n_ok < len(tip) and departure < 0:
        departure = max(n_ok, t0)  # diverged: departed where the path stopped being finite
    scores.update(
        dtw_mm=dtw,
        first_departure_step=departure,
        departed=departure >= 0,
        finite=n_ok == len(tip),
        pen_down_steps=int(down.sum()),
    )
    return scores


def _perturbations(engine: sim.Engine, cfg: EvalConfig) -> perturb.Perturbation:
    """The 2N perturbations of one character: N nominal, then N perturbed."""
    seeds = np.arange(cfg.first_seed, cfg.first_seed + cfg.seeds)
    nominal = engine.perturbations(seeds, 0.0, 0.0)
    perturbed = engine.perturbations(seeds, cfg.lighting_scale, cfg.pose_scale)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal, perturbed)


def _groups(n: int, batch: int | None) -> list[np.ndarray]:
    """Episode indices per rollout: chunks of `batch`, the last padded with its last index."""
    size = n if batch is None else min(batch, n)
    groups = []
    for start in range(0, n, size):
        idx = np.arange(start, min(start + size, n))
        groups.append(np.concatenate([idx, np.full(size - len(idx), idx[-1])]))
    return groups


# --------------------------------------------------------------------------------------------
# The video.

_VIDEO_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _video_step(engine: sim.Engine, size: int):
    """jit(vmap(step)): (pert, qpos_7, canvas, prev_tip_3, tip_3) -> (image, canvas), per seed."""
    cache = _VIDEO_FNS.setdefault(engine, {})
    if size in cache:
        return cache[size]
    ids, m0, ink_cfg = engine.ids, engine.mjx_model, engine.cfg.ink
    render_cfg = dataclasses.replace(engine.cfg.render, height=size, width=size)

    def step(pert, qpos_7, canvas_HxW, prev_tip_3, tip_3):
        m = perturb.apply_to_model(m0, pert, ids)
        d = render.kinematics(m, mjx.make_data(m).replace(qpos=qpos_7))
        pts = ink.world_to_paper(
            jnp.stack([prev_tip_3, tip_3]), d.xpos[ids.paper_body], d.xmat[ids.paper_body]
        )
        canvas_HxW = ink.deposit_path(canvas_HxW, pts, ink_cfg)
        image = render.render_video_frame(
            m, d, canvas_HxW, pert.lighting, ids.camera, ids, render_cfg
        )
        return image, canvas_HxW

    cache[size] = jax.jit(jax.vmap(step))
    return cache[size]


def _video_frames(
    engine: sim.Engine,
    cfg: EvalConfig,
    char: str,
    pert: perturb.Perturbation,
    labels: Sequence[str],
    qpos_VxTx7: np.ndarray,
    tip_VxTx3: np.ndarray,
    final_canvas_VxHxW: np.ndarray,
    paper_xy_Vx2: np.ndarray,
):
    """Yields the video frames (RGB) of V episodes of one character, one row per episode."""
    size = cfg.video_size
    step = _video_step(engine, size)
    n_video, n_steps = qpos_VxTx7.shape[:2]
    canvas = jnp.zeros((n_video, engine.cfg.ink.size, engine.cfg.ink.size), jnp.float32)
    tips = jnp.asarray(tip_VxTx3, jnp.float32)
    qpos = jnp.asarray(qpos_VxTx7, jnp.float32)
    hz = engine.cfg.control_hz

    def frame(images, canvases, t):
        rows = []
        for v in range(n_video):
            scene_img = np.array(images[v])
            box = ink.box_image(
                canvases[v], cfg.box.center_xy, cfg.box.size, tuple(paper_xy_Vx2[v]),
                engine.cfg.ink, size_px=size,
            )  # fmt: skip
            box = figures.to_rgb(box).copy()
            figures.put_text(scene_img, f"U+{ord(char):04X} {labels[v]}", (4, 14),
                             background=(255, 255, 255))  # fmt: skip
            figures.put_text(box, f"t = {t / hz:5.2f} s", (4, 14), background=(255, 255, 255))
            rows.append(figures.hstack([scene_img, box]))
        return figures.vstack(rows)

    images = None
    for t in range(n_steps):
        prev = tips[:, max(t - 1, 0)]
        images, canvas = step(pert, qpos[:, t], canvas, prev, tips[:, t])
        last = frame(np.asarray(images), np.asarray(canvas), t)
        yield last
    held = frame(np.asarray(images), final_canvas_VxHxW, n_steps - 1)
    for _ in range(int(round(cfg.video_hold_s * hz))):
        yield held


# --------------------------------------------------------------------------------------------
# The evaluation.


def _codepoint(char: str) -> str:
    return f"{ord(char):05x}"


def evaluate(
    engine: sim.Engine,
    agent: Agent,
    characters: str,
    cfg: EvalConfig,
    out_dir: str | Path,
    source: dict | None = None,
    offline: dict | None = None,
    progress: bool = True,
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
    out = prepare_out_dir(out_dir)
    mj_model = engine.model
    ids = engine.ids
    nominal_paper_xyz = np.asarray(mj_model.body_pos[ids.paper_body], np.float64)
    paper_z0 = cell.paper_z(mj_model)
    n = cfg.seeds
    seeds = list(range(cfg.first_seed, cfg.first_seed + n))
    pert_all = _perturbations(engine, cfg)
    paper_offset_Bx3 = np.asarray(pert_all.paper_offset_3, np.float64)
    paper_xy_Bx2 = nominal_paper_xyz[:2] + paper_offset_Bx3[:, :2]
    paper_z_B = paper_z0 + paper_offset_Bx3[:, 2]
    groups = _groups(2 * n, cfg.batch)
    video_idx = [0, *range(n, n + min(cfg.video_seeds, n))]
    video_labels = ["nominal", *(f"perturbed seed {s}" for s in seeds[: len(video_idx) - 1])]

    timing: dict[str, Any] = {"rollouts": [], "device": str(jax.devices()[0].device_kind)}
    per_char: dict[str, dict] = {}
    plots: dict[str, list[np.ndarray]] = {c: [] for c in CONDITIONS}
    grid_rows: list[np.ndarray] = []
    video_parts = []
    t_score = t_fig = 0.0

    for char in chars:
        glyph = glyph_of[char]
        cp = _codepoint(char)
        reference = expert_reference(mj_model, glyph, cfg.box)
        n_steps = math.ceil(cfg.episode_factor * reference.num_steps)
        if cfg.max_steps is not None:
            n_steps = min(n_steps, cfg.max_steps)
        if progress:
            print(
                f"{char} (U+{ord(char):04X}): {2 * n} episodes of {n_steps} control steps in "
                f"{len(groups)} rollout(s) of {len(groups[0])}",
                file=sys.stderr,
            )
        tip_BxTx3 = np.empty((2 * n, n_steps, 3), np.float32)
        canvas_BxHxW = np.empty((2 * n, engine.cfg.ink.size, engine.cfg.ink.size), np.float32)
        qpos_video = {}
        for idx in groups:
            pert = jax.tree.map(lambda x, idx=idx: x[idx], pert_all)
            state = agent.initial_state(char, len(idx))
            result = engine.rollout(agent.planner, state, pert, n_steps, progress=progress)
            tip_BxTx3[idx] = result.pose_BxTx7[:, :, :3]
            canvas_BxHxW[idx] = result.canvas_BxHxW
            for j, b in enumerate(idx):
                if b in video_idx:
                    qpos_video[int(b)] = result.qpos_BxTx7[j]
            timing["rollouts"].append(
                {
                    "character": char,
                    "episodes": len(idx),
                    "steps": n_steps,
                    "seconds": result.seconds,
                    "ik_seconds": result.ik_seconds,
                    "env_steps_per_s": len(idx) * (n_steps - 1) / result.seconds,
                }
            )

        t0 = time.perf_counter()
        entry: dict[str, Any] = {"codepoint": cp, "strokes": glyph.num_strokes,
                                 "episode_steps": n_steps, "expert_steps": reference.num_steps}  # fmt: skip
        boxes = {}
        for ci, cond in enumerate(CONDITIONS):
            episodes = []
            for k, seed in enumerate(seeds):
                b = ci * n + k
                canvas = np.nan_to_num(canvas_BxHxW[b], nan=0.0, posinf=1.0, neginf=0.0)
                box_img = ink.box_image(
                    canvas, cfg.box.center_xy, cfg.box.size, tuple(paper_xy_Bx2[b]),
                    engine.cfg.ink,
                )  # fmt: skip
                boxes[b] = box_img
                rel = f"canvases/{cp}/{cond}/{seed}.png"
                figures.save_png(out / rel, box_img)
                scores = score_episode(
                    tip_BxTx3[b], box_img, glyph, reference, float(paper_z_B[b]), cfg
                )
                episodes.append(
                    {
                        "seed": seed,
                        "canvas": rel,
                        "paper_offset_mm": [round(1e3 * v, 6) for v in paper_offset_Bx3[b]],
                        **scores,
                    }
                )
            score_dicts = [{k: v for k, v in e.items() if k not in _EPISODE_INFO} for e in episodes]
            entry[cond] = {"summary": metrics.aggregate(score_dicts), "episodes": episodes}
        entry["nominal_identical"] = bool(
            all(np.array_equal(canvas_BxHxW[k], canvas_BxHxW[0]) for k in range(n))
            and all(np.array_equal(tip_BxTx3[k], tip_BxTx3[0]) for k in range(n))
        )
        per_char[char] = entry
        t_score += time.perf_counter() - t0

        t0 = time.perf_counter()
        plot_row, grid_row = _figures(
            out, char, glyph, reference, entry, tip_BxTx3, paper_z_B, boxes, cfg, n
        )
        for ci, cond in enumerate(CONDITIONS):
            plots[cond].append(plot_row[ci])
        grid_rows.append(grid_row)
        t_fig += time.perf_counter() - t0
        if cfg.video:
            video_parts.append(
                (
                    char,
                    jax.tree.map(lambda x: x[np.asarray(video_idx)], pert_all),
                    np.stack([qpos_video[b] for b in video_idx]),
                    tip_BxTx3[video_idx],
                    canvas_BxHxW[video_idx],
                    paper_xy_Bx2[video_idx],
                )
            )

    t0 = time.perf_counter()
    figures.save_png(
        out / "figures" / "xy.png",
        figures.vstack([figures.hstack(plots[c], pad=6) for c in CONDITIONS], pad=6),
    )
    figures.save_png(out / "figures" / "canvases.png", figures.vstack(grid_rows, pad=6))
    t_fig += time.perf_counter() - t0

    t0 = time.perf_counter()
    if cfg.video:
        _write_video(out / "rollouts.mp4", engine, cfg, video_parts, video_labels)
        timing["video_s"] = time.perf_counter() - t0

    report = _nan_to_none(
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
                },
            },
            "config": _config_dict(cfg),
            "rollout": {
                "control_hz": engine.cfg.control_hz,
                "image_size": [engine.cfg.render.height, engine.cfg.render.width],
                "batch": len(groups[0]),
            },
            "summary": {
                cond: metrics.aggregate(
                    [
                        {k: v for k, v in e.items() if k not in _EPISODE_INFO}
                        for c in chars
                        for e in per_char[c][cond]["episodes"]
                    ]
                )
                for cond in CONDITIONS
            },
            "distribution_shift": _shift_table(chars, per_char, offline),
            "per_character": per_char,
        }
    )
    _write_json(out / "report.json", report)
    recordings.write_text_atomic(out / "REPORT.md", report_markdown(report, offline))
    timing.update(scoring_s=t_score, figures_s=t_fig, total_s=time.perf_counter() - t_start)
    _write_json(out / "timing.json", timing)
    return EvalResult(report=report, timing=timing, out_dir=out)


def _config_dict(cfg: EvalConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["box"] = {"center_xy": list(cfg.box.center_xy), "size_m": cfg.box.size}
    return d


def _write_json(path: Path, obj: Any) -> None:
    recordings.write_text_atomic(
        path, json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    )


def _shift_table(chars: list[str], per_char: dict, offline: dict | None) -> dict:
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


def _figures(out, char, glyph, reference, entry, tip_BxTx3, paper_z_B, boxes, cfg, n):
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


def _write_video(path: Path, engine, cfg: EvalConfig, parts, labels) -> None:
    size = cfg.video_size
    width, height = 2 * size, len(labels) * size
    with figures.Mp4Writer(path, engine.cfg.control_hz, (width, height)) as writer:
        for char, pert, qpos, tips, canvases, paper_xy in parts:
            for frame in _video_frames(
                engine, cfg, char, pert, labels, qpos, tips, canvases, paper_xy
            ):
                writer.write(frame)


def report_markdown(report: dict, offline: dict | None = None) -> str:
    """REPORT.md from report.json's content."""
    src = report["source"]
    if src.get("path"):
        what = f"Policy of checkpoint `{src['path']}` (step {src.get('step')})"
    else:
        what = f"The {report['agent']} (open-loop replay of its nominal plan)"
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
        "The nominal condition is exactly nominal for every seed, so its episodes are copies "
        "of one episode (completion is 0/N or N/N; the interval then describes no "
        "randomness): `identical` says whether they came out bit-identical.",
        "",
        "Canvas scores use the writing box at its world place (where the expert writes), cut "
        "from the seed's possibly moved sheet. Trajectory scores compare the measured tip "
        "with the expert's nominal plan; the closed loop's pen is down where the tip is below "
        "the seed's paper surface. Definitions: `calligrax/eval.py`, `calligrax/metrics.py`.",
        "",
        "## Completion and scores",
        "",
        "Completion: every stroke covered and little stray ink (`calligrax.metrics`). Means over "
        "episodes; DTW: pen-down tip path against the expert's nominal plan; departed: the tip "
        f"left the expert's by > {report['config']['score']['leave_tol_mm']:g} mm (x-y, same "
        "step, from the expert's first pen-down step on).",
        "",
        "| character | condition | completed | rate | 95% Wilson CI | strokes covered | "
        "Chamfer [mm] | IoU | stray | DTW [mm] | departed | median first departure [step] |",
        "| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def f(value, fmt):
        return "n/a" if value is None else format(value, fmt)

    for c, entry in report["per_character"].items():
        for cond in CONDITIONS:
            s = entry[cond]["summary"]
            k = sum(e["completion"] for e in entry[cond]["episodes"])
            lo, hi = s["completion_ci95"]
            note = " (identical)" if cond == "nominal" and entry["nominal_identical"] else ""
            lines.append(
                f"| {c} (U+{ord(c):04X}) | {cond}{note} | {k}/{s['n']} | "
                f"{s['completion_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | "
                f"{f(s.get('strokes_covered_mean'), '.2f')}/{entry['strokes']} | "
                f"{f(s.get('chamfer_mm_mean'), '.2f')} | {f(s.get('iou_mean'), '.3f')} | "
                f"{f(s.get('stray_fraction_mean'), '.3f')} | {f(s.get('dtw_mm_mean'), '.2f')} | "
                f"{f(s.get('departed_rate'), '.2f')} | "
                f"{f(s.get('first_departure_step_median'), '.0f')} |"
            )
    for cond in CONDITIONS:
        s = report["summary"][cond]
        lo, hi = s["completion_ci95"]
        lines.append(
            f"| all | {cond} | {round(s['completion_rate'] * s['n'])}/{s['n']} | "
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


def evaluate_checkpoint(
    path: str | Path,
    cfg: EvalConfig = EvalConfig(),
    characters: str | None = None,
    out: str | Path | None = None,
    engine: sim.Engine | None = None,
    progress: bool = True,
) -> EvalResult:
    """Loads a checkpoint, checks it against the engine, and `evaluate`s its policy.

    Args:
      path: a run folder (its newest checkpoint), `<run>/latest` or a ckpt_* folder.
      cfg: the evaluation config.
      characters: a subset of the checkpoint's characters (None: all of them).
      out: the report folder (default `<run_dir>/eval-<timestamp>`).
      engine: a prebuilt engine (default: the scene with `RolloutConfig(record_images=False)`,
        i.e. the demonstrations' 64x64 camera).
      progress: show progress bars.

    Raises:
      CheckpointError: a missing, corrupt or mismatched checkpoint.
    """
    ckpt = checkpoint.load_checkpoint(path)
    rollout_cfg = engine.cfg if engine is not None else sim.RolloutConfig(record_images=False)
    chars = check_compatible(ckpt.config, rollout_cfg.render, characters, ckpt.path)
    run_dir = ckpt.path.parent
    out = Path(out) if out is not None else run_dir / f"eval-{_timestamp()}"
    prepare_out_dir(out)  # refuse before the engine is built
    engine = engine or sim.Engine(scene.load_model(), rollout_cfg)
    agent = policy_agent(ckpt.params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, chars)
    source = {
        "path": str(ckpt.path),
        "step": ckpt.step,
        "run_dir": str(run_dir),
        "config_name": ckpt.config.name,
        "trained_characters": ckpt.config.data.characters,
    }
    offline = read_offline(run_dir)
    return evaluate(engine, agent, chars, cfg, out, source, offline, progress)


# --------------------------------------------------------------------------------------------
# CLI.


def main(argv: Sequence[str] | None = None) -> int:
    """Closed-loop evaluation of a trained policy across perturbation seeds."""
    parser = cli.ArgumentParser(prog="python -m calligrax.eval", description=main.__doc__)
    parser.add_argument(
        "--checkpoint", help="run folder, <run>/latest or ckpt_* (default: latest run in runs/)"
    )
    parser.add_argument(
        "--expert", action="store_true", help="evaluate the scripted expert's open-loop replay"
    )
    parser.add_argument("--characters", help="a subset of the checkpoint's characters")
    parser.add_argument("--seeds", type=int, default=EvalConfig.seeds, help="seeds per character")
    parser.add_argument("--first-seed", type=int, default=EvalConfig.first_seed)
    parser.add_argument("--lighting-scale", type=float, default=EvalConfig.lighting_scale)
    parser.add_argument("--pose-scale", type=float, default=EvalConfig.pose_scale)
    parser.add_argument("--batch", type=int, help="most episodes per rollout (default: 2 x seeds)")
    parser.add_argument(
        "--max-steps", type=int, help="cap on the episode length in control steps (smoke runs)"
    )
    parser.add_argument("--out", help="report folder (default <run_dir>/eval-<timestamp>)")
    parser.add_argument("--no-video", action="store_true", help="skip rollouts.mp4")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)

    cfg = EvalConfig(
        seeds=args.seeds,
        first_seed=args.first_seed,
        lighting_scale=args.lighting_scale,
        pose_scale=args.pose_scale,
        batch=args.batch,
        max_steps=args.max_steps,
        video=not args.no_video,
    )
    progress = not args.no_progress
    if args.expert:
        if args.checkpoint:
            raise ConfigError("--expert evaluates the scripted expert: drop --checkpoint")
        out = prepare_out_dir(args.out or RUNS_DIR / f"eval-expert-{_timestamp()}")
        engine = sim.Engine(scene.load_model(), sim.RolloutConfig(record_images=False))
        chars = args.characters or DEFAULT_CHARACTERS
        result = evaluate(
            engine, expert_agent(engine.model, cfg.box), chars, cfg, out, {}, None, progress
        )
    else:
        path = args.checkpoint or latest_run(RUNS_DIR)
        result = evaluate_checkpoint(path, cfg, args.characters, args.out, progress=progress)
    for cond in CONDITIONS:
        s = result.report["summary"][cond]
        lo, hi = s["completion_ci95"]
        dtw = s.get("dtw_mm_mean")
        print(
            f"{cond}: completion {s['completion_rate']:.2f} [{lo:.2f}, {hi:.2f}] over {s['n']} "
            f"episodes, DTW {'n/a' if dtw is None else f'{dtw:.2f} mm'}"
        )
    print(f"report: {result.out_dir / 'REPORT.md'} ({result.timing['total_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
