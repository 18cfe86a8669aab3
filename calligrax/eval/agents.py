"""What the engine can evaluate: the learned policy and the expert's replay (its plan, pressed
by feel)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from calligrax.policy import normalize, strokes
from calligrax.policy import planner as policy_planner
from calligrax.policy.config import ModelConfig
from calligrax.policy.rules import INPUT_RULES, PlannerRules
from calligrax.task import expert, glyphs
from calligrax.world import engine, episodes


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """Something the engine can run: a planner and its batched initial state.

    Attributes:
      name: what it is ("policy", "expert").
      planner: the per-seed planner (`calligrax.world.engine` module docstring); reused across rollouts.
      initial_state: the characters of B episodes -> the planner state with a leading axis
        B; every episode's state has the same shapes, whatever its character, so that one
        rollout takes episodes of several characters and the engine compiles once.
      rules: the hand rules its planner applies, as report.json records them (None: none).
    """

    name: str
    planner: engine.Planner
    initial_state: Callable[[Sequence[str]], Any]
    rules: dict | None = None


def policy_agent(
    params: Any,
    model_cfg: ModelConfig,
    norm: normalize.Normalization,
    control_hz: float,
    characters: Sequence[str] = (),
    rules: PlannerRules = PlannerRules(),
) -> Agent:
    """The learned policy as an `Agent` (one planner, its arguments the parameters, with `rules`).

    A stroke-guided policy's guide stacks are padded to the most strokes among `characters`
    (+ 1 blank), so that every episode's state has the same shapes and the engine compiles
    once; episodes of a character with more strokes than that get a larger stack
    (`policy_planner.guide_stack`), as do the others of their rollout.
    """
    planner = policy_planner.make_planner(params, model_cfg, norm, control_hz, rules=rules)
    slots = strokes.guide_slots(characters, model_cfg.stroke_guide) if characters else None

    def initial_state(chars_B: Sequence[str]) -> policy_planner.PlannerState:
        need = strokes.guide_slots(list(dict.fromkeys(chars_B)), model_cfg.stroke_guide)
        width = max(need, slots or 0)
        stacks = {c: policy_planner.guide_stack(model_cfg, c, width) for c in set(chars_B)}
        return policy_planner.initial_state(
            model_cfg, *(np.stack(rows) for rows in zip(*(stacks[c] for c in chars_B)))
        )

    recorded = {"planner": rules.to_dict(), "input": INPUT_RULES.to_dict()}
    return Agent("policy", planner, initial_state, recorded)


def expert_agent(
    mj_model, box: glyphs.WritingBox = glyphs.WritingBox(), characters: Sequence[str] = ()
) -> Agent:
    """The scripted expert replaying its nominal plan, in x-y open loop, pressing by feel (a
    baseline, and for tests); its plans are padded to the longest of `characters`' and the
    episodes', so that one state shape serves them all."""
    plans: dict[str, expert.Plan] = {}

    def plan_of(char: str) -> expert.Plan:
        if char not in plans:
            plans[char] = episodes.reference_plan(mj_model, glyphs.load_glyph(char), box)
        return plans[char]

    def initial_state(chars_B: Sequence[str]) -> dict:
        length = max((plan_of(c).num_steps for c in characters), default=0)
        return engine.expert_state([plan_of(c) for c in chars_B], length=length or None)

    return Agent("expert", engine.expert_planner, initial_state)
