"""The training config: typed frozen sections, named configs and `field=value` overrides
(parsed by `calligrax.config`, as every command's)."""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calligrax import config, resources
from calligrax.errors import CalligraxError, ConfigError
from calligrax.policy import augment as policy_augment
from calligrax.policy import loss as policy_loss
from calligrax.policy.config import ModelConfig
from calligrax.policy.rules import PlannerRules, check_model

CONFIG_DIR = resources.CONFIG_DIR
"""Where the named configs live (`calligrax/configs`, inside the package)."""


# --------------------------------------------------------------------------------------------
# Config.


@dataclass(frozen=True)
class DataConfig:
    """Which demonstrations, and how they are split.

    Attributes:
      demos: folder of the MCAP demonstrations (generated there when missing).
      characters: the characters, one string, or `@NAME` for a packaged list
        (`calligrax/characters/NAME.txt`, e.g. `@wide`), read when the config is made.
      per_character: demonstrations per character (indices 0 .. per_character - 1).
      val_per_character: per character, the first this many are validation.
      val_windows: windows of the fixed validation subset scored during training.
      dart_noise_mm, dart_holds: DART's noise in the demonstrations (`calligrax.demos
        --noise --holds`, docs/decisions.md#dart): the x-y drift's std, mm, and the per-step
        chance of a stall; 0 and 0: the expert's own execution. The folder's demonstrations
        must have been made with the same (checked when they are read).
      dart_start: with DART noise, the pose scale of the perturbed initial joints the
        executions start from (`calligrax.demos --start`; 1: evaluation's spread).
    """

    demos: str = "data/demos"
    characters: str = resources.DEFAULT_CHARACTERS
    per_character: int = 20
    val_per_character: int = 2
    val_windows: int = 256
    dart_noise_mm: float = 0.0
    dart_holds: float = 0.0
    dart_start: float = 1.0

    def __post_init__(self):
        if self.characters.startswith("@"):
            try:
                object.__setattr__(self, "characters", resources.characters(self.characters))
            except CalligraxError as err:
                raise ConfigError(f"data.characters={self.characters!r}: {err}") from None
        if not 0 <= self.dart_noise_mm <= 10:
            raise ConfigError(f"data.dart_noise_mm={self.dart_noise_mm}: must be in [0, 10] mm")
        if not 0 <= self.dart_holds < 1:
            raise ConfigError(f"data.dart_holds={self.dart_holds}: must be in [0, 1) per step")
        if not 0 <= self.dart_start <= 10:
            raise ConfigError(f"data.dart_start={self.dart_start}: must be in [0, 10]")
        if not self.characters or len(set(self.characters)) != len(self.characters):
            raise ConfigError(
                f"data.characters={self.characters!r}: must be non-empty, each character once"
            )
        if not 1 <= self.per_character <= 1000:
            raise ConfigError(
                f"data.per_character={self.per_character}: must be in [1, 1000] (the "
                "demonstrations' style seeds, calligrax.data.generate.style_seed)"
            )
        if not 0 <= self.val_per_character < self.per_character:
            raise ConfigError(
                f"data.val_per_character={self.val_per_character}: must be in "
                f"[0, data.per_character - 1 = {self.per_character - 1}]"
            )
        if self.val_windows < 1:
            raise ConfigError(f"data.val_windows={self.val_windows}: must be >= 1")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping, linear warmup and cosine decay.

    Attributes:
      lr: peak learning rate.
      warmup_steps: linear warmup from 0 to `lr`.
      final_lr_fraction: the cosine decays to `lr` times this at the last step.
      grad_clip: maximum global gradient norm.
      weight_decay: decoupled weight decay of the weight matrices and kernels (not of biases
        and norm parameters).
      b1, b2: Adam's moment decay rates.
      average_decay: the decay of the parameters' exponential moving average, the policy
        that rollouts, evaluation and validation use (`optim.param_average`,
        docs/decisions.md#param-average); 0: none, the last update's parameters.
    """

    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    grad_clip: float = 1.0
    weight_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    average_decay: float = 0.999

    def __post_init__(self):
        if not self.lr > 0:
            raise ConfigError(f"optim.lr={self.lr}: must be > 0")
        if self.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps={self.warmup_steps}: must be >= 0")
        if not 0 <= self.final_lr_fraction <= 1:
            raise ConfigError(
                f"optim.final_lr_fraction={self.final_lr_fraction}: must be in [0, 1]"
            )
        if not self.grad_clip > 0:
            raise ConfigError(f"optim.grad_clip={self.grad_clip}: must be > 0")
        if not self.weight_decay >= 0:
            raise ConfigError(f"optim.weight_decay={self.weight_decay}: must be >= 0")
        for name in ("b1", "b2", "average_decay"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"optim.{name}={getattr(self, name)}: must be in [0, 1)")


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger rounds at the end of training (`calligrax.train.dagger`, docs/decisions.md#dagger).

    Attributes:
      rounds: rounds of (roll out the policy, label its states with the expert, train on);
        0: plain behaviour cloning (configs/plain.json).
      episodes: episodes per character per round.
      steps_per_round: optimizer updates after each round's rollouts (part of `steps`).
      lighting_scale, pose_scale: the rollouts' perturbation, as evaluation's.
    """

    rounds: int = 3
    episodes: int = 16
    steps_per_round: int = 1400
    lighting_scale: float = 1.0
    pose_scale: float = 1.0

    def __post_init__(self):
        if self.rounds < 0:
            raise ConfigError(f"dagger.rounds={self.rounds}: must be >= 0")
        for name in ("episodes", "steps_per_round"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dagger.{name}={getattr(self, name)}: must be >= 1")
        if self.rounds > 99 or self.episodes > 1000:
            raise ConfigError(
                f"dagger.rounds={self.rounds}, dagger.episodes={self.episodes}: at most 99 "
                "rounds of 1000 episodes (their seeds, calligrax.train.dagger.dagger_seed)"
            )
        for name in ("lighting_scale", "pose_scale"):
            if getattr(self, name) < 0:
                raise ConfigError(f"dagger.{name}={getattr(self, name)}: must be >= 0")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written into its folder and every checkpoint).

    Attributes:
      data, model, loss, augment, optim, dagger: the sections.
      rules: the planner's hand rules the policy writes with: in the DAgger rounds' rollouts
        and, unless evaluation's `rules.*` override them, in evaluation
        (docs/decisions.md#rules-in-config).
      steps: optimizer updates in all, DAgger rounds included (the cosine schedule spans
        them; the last `dagger.rounds * dagger.steps_per_round` come after rollouts).
      batch_size: windows per update.
      log_every: steps per line of metrics.jsonl (means over those steps).
      ckpt_every: steps between checkpoints (one is also written at the end).
      eval_every: steps between scores of the fixed validation subset.
      keep_checkpoints: keep the newest this many checkpoints (0 = all).
      seed: the root of every PRNG key of the run.
      name: prefix of the run folder.
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: policy_loss.LossConfig = field(default_factory=policy_loss.LossConfig)
    augment: policy_augment.AugmentConfig = field(default_factory=policy_augment.AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    rules: PlannerRules = field(default_factory=PlannerRules)
    steps: int = 9800  # 5600 plain, then 3 rounds of 1400 (docs/decisions.md#default-recipe)
    batch_size: int = 16
    log_every: int = 25
    ckpt_every: int = 500
    eval_every: int = 250
    keep_checkpoints: int = 3
    seed: int = 0
    name: str = "default"

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "eval_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)}: must be >= 1")
        if self.steps - self.dagger.rounds * self.dagger.steps_per_round < 1:
            raise ConfigError(
                f"steps={self.steps} leaves no updates before the DAgger rounds "
                f"({self.dagger.rounds} x dagger.steps_per_round={self.dagger.steps_per_round})"
                ": raise steps or lower the rounds"
            )
        check_model(self.rules, self.model)
        if self.keep_checkpoints < 0:
            raise ConfigError(f"keep_checkpoints={self.keep_checkpoints}: must be >= 0 (0 = all)")
        if not self.name or any(c in self.name for c in "/\\\0") or self.name.startswith("."):
            raise ConfigError(f"name={self.name!r}: must be a plain folder name")


REMOVED_FIELDS = {
    "model.stroke_start": (False, "removed-stroke-start"),
    "model.stroke_time": ("turn", "removed-stroke-time-phase"),
    "model.time_skip": (False, "removed-time-skip"),
    "augment.pose_drift_along": (1.0, "removed-pose-drift-along"),
    "dagger.label_step": (0.012, "dagger"),  # its default: the feedback expert bounds its labels
    "model.compression_input": (False, "removed-compression-input"),
    "model.residual_pose": (True, "removed-absolute-pose"),  # True: the residual that remains
    "data.target": ("command", "removed-measured-target"),
    "dagger.beta": (0.0, "removed-dagger-beta"),
    "model.glimpse_coarse": (0, "removed-glimpse-coarse"),
}
"""Fields removed (measured no better, or never used): (off value, decision anchor). A saved
config (an older checkpoint's or run's) that holds one at its off value loads without it."""


ADDED_FIELDS = {
    "optim.average_decay": (0.0, "param-average"),
    "rules.lift_at_end": (None, "lift-at-end"),
    "rules.lead_on": (None, "lead-on"),
    "rules.approach": (None, "approach"),
    "rules.lift_until_turn": (False, "approach"),
    "rules.approach_glide": (False, "approach"),
    "rules.press_near_start": (False, "approach"),
}
"""Fields added with a default that changes the run: (what a config saved without the field
meant, decision anchor). A saved config (a checkpoint's, a run's config.json) that lacks one
loads with that value, not the new default."""


def _as_saved(d: Any) -> Any:
    """A saved config dict with each added field it lacks set to what it meant (`ADDED_FIELDS`)."""
    if not isinstance(d, dict):
        return d
    out = copy.deepcopy(d)
    for path, (meant, _) in ADDED_FIELDS.items():
        *sections, leaf = path.split(".")
        node = out
        for section in sections:  # a section the saved config lacks held the same meaning
            node = node.setdefault(section, {}) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf not in node:
            node[leaf] = meant
    return out


config_to_dict = config.to_dict
parse_override = config.parse_override


def config_from_dict(d: Any) -> TrainConfig:
    """Nested dict (a config.json, a checkpoint's) -> `TrainConfig`; missing fields keep defaults.

    Raises:
      ConfigError: an unknown field (listing the valid ones) or a value of the wrong type.
    """
    return config.from_dict(_as_saved(d), TrainConfig, removed=REMOVED_FIELDS)


def _merge(base: dict, overrides: dict) -> dict:
    return config.merge(base, overrides, TrainConfig, removed=REMOVED_FIELDS)


def apply_overrides(cfg: TrainConfig, *overrides: dict | str) -> TrainConfig:
    """`cfg` with nested-dict or `field=value` overrides applied in order (`calligrax.config`)."""
    return config.apply_overrides(cfg, *overrides, removed=REMOVED_FIELDS)


def available_configs() -> list[str]:
    """Names of the named configs in `CONFIG_DIR`."""
    return resources.config_names()


REMOVED_CONFIGS = {
    "dagger": "DAgger is the default recipe now: leave --config dagger out "
    "(--config plain for behaviour cloning alone; docs/decisions.md#default-recipe)",
    "general": "its rules are the default's now: leave --config general out "
    "(docs/decisions.md#approach)",
}
"""Named configs that are gone: the one line that says what to use instead."""


def named_config(name: str, _chain: tuple[str, ...] = ()) -> dict:
    """The overrides of a named config (or of a .json file path, a run's config.json too),
    the configs it names in `"base"` (a name or a list) merged first; "description" and
    "parallel" are dropped."""
    if name in REMOVED_CONFIGS:
        raise ConfigError(f"config {name!r} was removed: {REMOVED_CONFIGS[name]}")
    path = Path(name) if name.endswith(".json") else CONFIG_DIR / f"{name}.json"
    if not path.is_file():
        raise ConfigError(
            f"unknown config {name!r}; the named configs are {', '.join(available_configs())}"
            " (or pass a path to a .json file)"
        )
    if name in _chain:
        raise ConfigError(f"config {name!r} builds on itself: {' -> '.join((*_chain, name))}")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"config {path} is not valid JSON: {err}") from None
    if not isinstance(d, dict):
        raise ConfigError(f"config {path}: expected a JSON object of overrides")
    d.pop("description", None)
    if "parallel" in d:  # a run's config.json (the devices it ran on, not a setting): saved
        d = _as_saved(d)
        d.pop("parallel")
    bases = d.pop("base", [])
    bases = [bases] if isinstance(bases, str) else bases
    if not isinstance(bases, list) or not all(isinstance(b, str) for b in bases):
        raise ConfigError(f'config {path}: "base" must be a config name or a list of them')
    merged: dict = {}
    for base in bases:
        merged = _merge(merged, named_config(base, (*_chain, name)))
    return _merge(merged, d)


def resolve_config(names: Sequence[str] = (), sets: Sequence[str] = ()) -> TrainConfig:
    """The default, then each named config in order, then the `field=value` overrides.

    The run name is the config names joined by "+" ("default" for none) unless a config or an
    override sets `name`.
    """
    cfg = TrainConfig()
    named = [named_config(n) for n in names]
    cfg = apply_overrides(cfg, *named, *sets)
    sets_name = any(parse_override(s).get("name") is not None for s in sets)
    if names and not sets_name and not any("name" in d for d in named):
        cfg = dataclasses.replace(cfg, name="+".join(Path(n).stem for n in names))
    return cfg
