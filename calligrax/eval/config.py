"""What a closed-loop evaluation runs: seeds, conditions, episode length, outputs, rules.

`EvalConfig` is overridden as every config is (`calligrax.config`): `seeds=64`,
`factors=light_direction,sheet_xy`, `score.max_stray=0.2`, `rules.press_step=none`, `rules=none`.
"""

from __future__ import annotations

import dataclasses

from calligrax import resources
from calligrax.errors import ConfigError
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs, metrics
from calligrax.world import episodes, perturb

CONDITIONS = ("nominal", "perturbed")
DEFAULT_CHARACTERS = resources.DEFAULT_CHARACTERS  # for --expert (a checkpoint brings its own)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate and how.

    Attributes:
      seeds: N, perturbation seeds per character (and nominal copies).
      first_seed: the first perturbation seed.
      lighting_scale: scale of the lighting perturbation of the `perturbed` condition.
      pose_scale: scale of the pose perturbation of the `perturbed` condition.
      factors: the quantities the `perturbed` condition perturbs (`perturb.FACTORS` names;
        default all of them).
      batch: the most episodes per rollout, over every character (None: the device's
        default, `world.episodes.default_batch`).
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
      rules: the planner's hand rules the policy writes with (None: the checkpoint's own,
        `TrainConfig.rules`; `checkpoints.eval_config` sets `rules.FIELD=VALUE` over those).
        report.json records the rules that ran under "rules", not in its "config".
    """

    seeds: int = 64
    first_seed: int = 0
    lighting_scale: float = 1.0
    pose_scale: float = 1.0
    factors: tuple[str, ...] = perturb.FACTORS
    batch: int | None = None
    episode_factor: float = episodes.EPISODE_FACTOR
    max_steps: int | None = None
    box: glyphs.WritingBox = glyphs.WritingBox()
    score: metrics.ScoreConfig = metrics.ScoreConfig()
    plot_seeds: int = 8
    grid_seeds: int = 15
    video: bool = True
    video_seeds: int = 1
    video_size: int = 256
    video_hold_s: float = 1.0
    rules: PlannerRules | None = None

    def __post_init__(self):
        perturb.PerturbConfig(self.lighting_scale, self.pose_scale)  # validates the scales
        perturb.check_factors(self.factors)
        if not self.factors:
            raise ConfigError(f"EvalConfig.factors is empty: give some of {perturb.FACTORS}")
        for name, low in (("seeds", 1), ("first_seed", 0), ("plot_seeds", 1), ("grid_seeds", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"EvalConfig.{name}={value!r}: must be an integer >= {low}")
        if self.first_seed + self.seeds > perturb.EVAL_SEED_LIMIT:
            raise ConfigError(
                f"seeds {self.first_seed}..{self.first_seed + self.seeds - 1}: evaluation's "
                f"seeds stay below {perturb.EVAL_SEED_LIMIT} (training rollouts use those above)"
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
