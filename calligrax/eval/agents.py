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
from calligrax.world import cell, engine


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """Something the engine can run: a planner and its batched initial state.

    Attributes:
      name: what it is ("policy", "expert").
      planner: the per-seed planner (`calligrax.world.engine` module docstring); reused across rollouts.
      initial_state: (character, batch size B) -> the planner state with a leading axis B.
      rules: the hand rules its planner applies, as report.json records them (None: none).
    """

    name: str
    planner: engine.Planner
    initial_state: Callable[[str, int], Any]
    rules: dict | None = None


def policy_agent(
    params: Any,
    model_cfg: ModelConfig,
    norm: normalize.Normalization,
    control_hz: float,
    characters: Sequence[str] = (),
    rules: PlannerRules = PlannerRules(),
) -> Agent:
    """The learned policy as an `Agent` (one planner, closed over the parameters, with `rules`).

    A stroke-guided policy's guide stacks are padded to the most strokes among `characters`
    (+ 1 blank), so that every character's rollout has the same state shapes and the engine
    compiles once; a character with more strokes than that gets its own, larger stack
    (`policy_planner.guide_stack`).
    """
    planner = policy_planner.make_planner(params, model_cfg, norm, control_hz, rules=rules)
    slots = strokes.guide_slots(characters, model_cfg.stroke_guide) if characters else None

    def initial_state(char: str, batch: int) -> policy_planner.PlannerState:
        stacks = policy_planner.guide_stack(model_cfg, char, slots)
        return policy_planner.initial_state(
            model_cfg, *(np.broadcast_to(a, (batch, *a.shape)) for a in stacks)
        )

    recorded = {"planner": rules.to_dict(), "input": INPUT_RULES.to_dict()}
    return Agent("policy", planner, initial_state, recorded)


def expert_reference(mj_model, glyph: glyphs.Glyph, box: glyphs.WritingBox) -> expert.Plan:
    """The expert's nominal plan of `glyph` from the home pose onto the nominal sheet."""
    return expert.plan(
        glyph, box, start_tip_3=cell.home_tip(mj_model), paper_z=cell.paper_z(mj_model)
    )


def expert_agent(mj_model, box: glyphs.WritingBox = glyphs.WritingBox()) -> Agent:
    """The scripted expert replaying its nominal plan, in x-y open loop, pressing by feel (a
    baseline, and for tests)."""
    plans: dict[str, expert.Plan] = {}

    def initial_state(char: str, batch: int) -> dict:
        if char not in plans:
            plans[char] = expert_reference(mj_model, glyphs.load_glyph(char), box)
        return engine.expert_state([plans[char]], batch)

    return Agent("expert", engine.expert_planner, initial_state)
