"""The checkpoint an evaluation runs: the latest run's, loaded and checked against the engine
and the characters; whether a character is one it was trained on; the evaluation's config,
its rules over the checkpoint's."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from calligrax import config, io
from calligrax.errors import CheckpointError, ConfigError
from calligrax.eval.config import EvalConfig
from calligrax.policy.config import ModelConfig
from calligrax.task import glyphs
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import render


def latest_run(runs_dir: str | Path = io.RUNS_DIR) -> Path:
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

    Any character KanjiVG covers may be asked for, trained on or not: the policy is
    conditioned on the reference glyph, rendered from KanjiVG (a whole-glyph image, or a stroke
    guide and the glimpse ahead), and none of its weights belongs to one character, so nothing
    stops it from being shown one it never saw.

    Args:
      config: the checkpoint's `train.TrainConfig`.
      render_cfg: the engine's camera settings (`RolloutConfig.render`).
      characters: the characters to evaluate (None: all the checkpoint was trained on).
      where: the checkpoint path, for messages.

    Raises:
      CheckpointError: the policy sees images of another size than the engine renders.
      UnknownCharacterError: a requested character that KanjiVG does not cover.
    """
    model_cfg = getattr(config, "model", None)
    trained = getattr(getattr(config, "data", None), "characters", None)
    if not isinstance(model_cfg, ModelConfig) or not isinstance(trained, str):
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
    chars = "".join(dict.fromkeys(characters))
    for c in chars:
        glyphs.load_glyph(c)  # UnknownCharacterError naming it
    return chars


def default_rollout(ik: str = "graph") -> world_engine.RolloutConfig:
    """Evaluation's engine config: the default rollout without the recorded camera images,
    with IK backend `ik` (`RolloutConfig.ik_backend`)."""
    return world_engine.RolloutConfig(record_images=False, ik_backend=ik)


def load_policy(
    path: str | Path,
    characters: str | None,
    engine: world_engine.Engine | None = None,
    ik: str = "graph",
) -> tuple[checkpoint.Checkpoint, str, world_engine.RolloutConfig]:
    """Loads a checkpoint and checks it against the engine and the characters (`check_compatible`).

    Args:
      path: a run folder (its chosen checkpoint, else its newest: `checkpoint.resolve_policy`),
        `<run>/latest`, `<run>/best` or a ckpt_* folder.
      characters: the characters to write (None: all the checkpoint was trained on).
      engine: the engine it will run in (None: the default one, not built here).
      ik: the default engine's IK backend (`RolloutConfig.ik_backend`).

    Returns:
      (the checkpoint, the characters, the engine's `RolloutConfig`).

    Raises:
      CheckpointError: a missing, corrupt or mismatched checkpoint.
      UnknownCharacterError: a character KanjiVG lacks.
    """
    ckpt = checkpoint.load_checkpoint(checkpoint.resolve_policy(path))
    rollout_cfg = engine.cfg if engine is not None else default_rollout(ik)
    chars = check_compatible(ckpt.config, rollout_cfg.render, characters, ckpt.path)
    return ckpt, chars, rollout_cfg


def training_mark(char: str, trained: str) -> str:
    """Whether `char` is among the `trained` characters: "trained" or "unseen"."""
    return "trained" if char in trained else "unseen"


def eval_config(
    overrides: Sequence[str | dict], path: str | Path | None = None, base: EvalConfig = EvalConfig()
) -> EvalConfig:
    """`base` with `FIELD=VALUE` overrides (`calligrax.config`), `rules.FIELD=VALUE` set over
    the planner rules of the checkpoint at `path` (`load_policy`'s; None: the defaults).

    Every name and value is checked before the checkpoint is read. Without a rules override,
    `rules` stays `base.rules` (None: the checkpoint's own, read when it is loaded).

    Raises:
      ConfigError: a bad field or value; CheckpointError: no readable checkpoint at `path`.
    """
    cfg = config.apply_overrides(base, *overrides)
    if path is None or base.rules is not None or "rules" not in config.overridden(overrides):
        return cfg
    own = checkpoint.read_config(checkpoint.resolve_policy(path)).rules
    return config.apply_overrides(dataclasses.replace(base, rules=own), *overrides)
