"""The learned policy writes one character once (`calligrax write`, `python -m calligrax.write`).

The policy of a checkpoint (default: the latest run under runs/, as `calligrax.eval`) writes
CHAR, any character KanjiVG covers, trained on or not, in the batched engine: one episode of
evaluation's nominal condition (perturbation seed 0 at scales 0, evaluation's nominal seed 0),
as long as evaluation's, run and scored as evaluation's are (`calligrax.world.episodes`).
The writing box is saved as `calligrax.expert` saves it: 200x200 grey, ink dark on white, row 0
the character's top, column 0 its left. `--video` re-renders the episode beside its writing
box, as evaluation's rollouts.mp4. It prints whether the writing completes
(`calligrax.task.metrics`) and its Chamfer distance to KanjiVG's strokes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from calligrax import io
from calligrax.eval.agents import Agent, policy_agent
from calligrax.eval.checkpoints import latest_run, load_policy, training_mark
from calligrax.eval.config import EvalConfig
from calligrax.eval.video import write_video
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs
from calligrax.viz import figures
from calligrax.world import engine as world_engine
from calligrax.world import episodes, scene

NOMINAL_SEED = 0
"""The perturbation seed of the episode (at scales 0: evaluation's first nominal episode)."""


@dataclasses.dataclass(frozen=True)
class Written:
    """One character written once (`write_character`).

    Attributes:
      char: the character.
      training: "trained" or "unseen" (None: not known, e.g. the expert).
      box_HxW: the final writing box, uint8, 255 paper, 0 ink (`episodes.writing_box`).
      scores: `episodes.score_episode`'s scores (completion, chamfer_mm, ...).
      steps: the episode's control steps.
    """

    char: str
    training: str | None
    box_HxW: np.ndarray
    scores: dict
    steps: int


def write_character(
    engine: world_engine.Engine,
    agent: Agent,
    char: str,
    cfg: EvalConfig = EvalConfig(),
    video: str | Path | None = None,
    trained: str | None = None,
    progress: bool = True,
) -> Written:
    """`agent` writes `char` once, in the nominal condition, and scores it.

    Args:
      engine: the batched engine (its render size must fit the agent's planner).
      agent: what writes (`policy_agent`; `expert_agent` works too).
      char: one character KanjiVG covers.
      cfg: evaluation's episode length, writing box, score thresholds and video settings (its
        seeds and conditions are not used).
      video: an .mp4 to write the episode to (None: none).
      trained: the characters the agent was trained on (None: not known).
      progress: show a progress bar.

    Raises:
      UnknownCharacterError: a character KanjiVG lacks.
    """
    glyph = glyphs.load_glyph(char)
    reference = episodes.reference_plan(engine.model, glyph, cfg.box)
    n_steps = episodes.episode_steps(reference, cfg.episode_factor, cfg.max_steps)
    pert = engine.perturbations(np.array([NOMINAL_SEED]), 0.0, 0.0)
    done = episodes.rollout(
        engine, agent.planner, agent.initial_state([char]), pert, [n_steps], 1, progress
    ).rollout
    _, paper_xy_Bx2, paper_z_B = engine.paper_places(pert)
    box_HxW = episodes.writing_box(done.canvas_BxHxW[0], cfg.box, paper_xy_Bx2[0], engine.cfg.ink)
    scores = episodes.score_episode(
        done.pose_BxTx7[0, :, :3], box_HxW, glyph, reference, float(paper_z_B[0]), cfg.box,
        cfg.score,
    )  # fmt: skip
    if video is not None:
        joints_1xTx8 = np.concatenate([done.qpos_BxTx7, done.compression_BxT[..., None]], -1)
        part = (char, pert, joints_1xTx8, done.canvas_BxHxW, paper_xy_Bx2)
        write_video(Path(video), engine, cfg, [part], ["nominal"])
    mark = None if trained is None else training_mark(char, trained)
    return Written(char, mark, box_HxW, scores, n_steps)


def write_checkpoint(
    path: str | Path | None,
    char: str,
    out: str | Path,
    video: str | Path | None = None,
    cfg: EvalConfig = EvalConfig(),
    engine: world_engine.Engine | None = None,
    rules: PlannerRules | None = None,
    progress: bool = True,
) -> Written:
    """A checkpoint's policy writes `char` once (`write_character`); saves the writing box.

    Every input is checked before the engine is built, in this order: the character, the
    output files, the checkpoint. The PNG and the video are each written whole or not at all.

    Args:
      path: a run folder (its newest checkpoint), `<run>/latest` or a ckpt_* folder (None:
        the latest run under runs/, `latest_run`).
      char: one character KanjiVG covers.
      out: the PNG of the writing box.
      video: an .mp4 of the episode (None: none).
      cfg: evaluation's episode settings.
      engine: a prebuilt engine (default: evaluation's, the demonstrations' 64x64 camera).
      rules: the planner's hand rules (None: the checkpoint's own, `TrainConfig.rules`, as
        evaluation's).
      progress: show a progress bar.

    Raises:
      UnknownCharacterError: a character KanjiVG lacks.
      ConfigError: `out` or `video` cannot be written.
      CheckpointError: no checkpoint, or a corrupt or mismatched one.
    """
    glyphs.load_glyph(char)
    out = io.check_output_file(out, "--out", ".png")
    if video is not None:
        video = io.check_output_file(video, "--video", ".mp4")
    ckpt, _, rollout_cfg = load_policy(path or latest_run(io.RUNS_DIR), char, engine)
    engine = engine or world_engine.Engine(scene.load_model(), rollout_cfg)
    rules = ckpt.config.rules if rules is None else rules
    agent = policy_agent(
        ckpt.policy_params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, char, rules
    )
    trained = ckpt.config.data.characters
    written = write_character(engine, agent, char, cfg, video, trained, progress)
    figures.save_png(out, written.box_HxW)
    return written
