"""Where a policy's closed loop leaves the expert: the tip, step by step, against the plan.

    python experiments/diagnose_closed_loop.py runs/<run> --character 一 [--steps 160]

Rolls the checkpoint's policy out once under the nominal condition (one seed, no
perturbation) next to the scripted expert's nominal plan, and prints every `--every` steps the
policy's measured tip, the expert's commanded tip, their x-y distance, the heights above the
paper, the policy's speed as a fraction of the expert's and, for a stroke-guided policy, the
stroke its clock is on and whether it pressed (replayed from the recorded observations: the
planner is deterministic). The questions it answers: does the policy move at the expert's
pace, does it come down to the paper and press, where does it drift, and which stroke does
it think it is writing. At the end: the hops (steps where the planner presses but the tip is
more than 0.5 mm above the paper after touching it in the same press: the arm's dynamics, not
a lift) and the largest turn the planner's target orientation asks of the measured one
(`PlannerRules.max_turn_deg` caps it).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.eval import agents
from calligrax.policy import planner
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs
from calligrax.train import checkpoint
from calligrax.world import cell, scene
from calligrax.world import engine as world_engine
from calligrax.world import episodes as world_episodes


def nominal_rollout(
    ckpt: checkpoint.Checkpoint, engine: world_engine.Engine, char: str, steps: int
) -> tuple[agents.Agent, world_engine.Observation, planner.PlannerState]:
    """The checkpoint's policy writing `char` once under the nominal condition, recorded.

    Returns:
      (agent, obs_T, state0): the agent, what its planner observed at each of the `steps`
      steps (unbatched), and the planner's initial state, so that a `lax.scan` of
      `agent.planner` over obs_T from state0 replays the episode exactly (it is deterministic).
    """
    agent = agents.policy_agent(
        ckpt.params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, [char]
    )
    pert = engine.perturbations(np.zeros(1, np.int32), 0.0, 0.0)
    result = engine.rollout(agent.planner, agent.initial_state([char]), pert, steps)
    obs_T = world_engine.Observation(
        image_HxWx3=jnp.asarray(result.image_BxTxHxWx3[0]),
        pose_7=jnp.asarray(result.pose_BxTx7[0], jnp.float32),
        compression=jnp.asarray(result.compression_BxT[0], jnp.float32),
        step=jnp.arange(steps, dtype=jnp.int32),
    )
    return agent, obs_T, jax.tree.map(lambda x: x[0], agent.initial_state([char]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a run folder or a ckpt_* folder")
    parser.add_argument("--character", default="一")
    parser.add_argument("--steps", type=int, default=None, help="default: the plan's length")
    parser.add_argument("--every", type=int, default=10)
    args = parser.parse_args()

    ckpt = checkpoint.load_checkpoint(args.checkpoint)
    engine = world_engine.Engine(scene.load_model(), world_engine.RolloutConfig(record_images=True))
    plan = world_episodes.reference_plan(
        engine.model, glyphs.load_glyph(args.character), glyphs.WritingBox()
    )
    steps = args.steps or plan.num_steps
    agent, obs_T, state0 = nominal_rollout(ckpt, engine, args.character, steps)
    tip = np.asarray(obs_T.pose_7[:, :3], np.float64)

    # The planner again over what it observed: its clock and press decision per step.
    def replay(state, obs):
        target_7, state = agent.planner(state, obs)
        return state, (state.clock.index, state.pen_down, target_7)

    stroke_T, press_T, target_Tx7 = (np.asarray(a) for a in jax.lax.scan(replay, state0, obs_T)[1])
    ref = plan.pose_Tx7[np.minimum(np.arange(steps), plan.num_steps - 1), :3].astype(np.float64)
    paper_z = cell.paper_z(engine.model)
    v_pol = np.linalg.norm(np.diff(tip, axis=0), axis=1)
    v_ref = np.linalg.norm(np.diff(ref, axis=0), axis=1)
    print(f"{'step':>4} {'policy x,y [mm]':>18} {'expert x,y [mm]':>18} {'dxy':>6} "
          f"{'z pol':>7} {'z exp':>7} {'speed ratio':>11} {'stroke':>6} {'press':>5}")  # fmt: skip
    for t in range(0, steps, args.every):
        s = slice(max(t - args.every, 0), max(t, 1))
        ratio = v_pol[s].sum() / max(v_ref[s].sum(), 1e-9)
        print(
            f"{t:4d} {tip[t, 0] * 1e3:8.2f},{tip[t, 1] * 1e3:8.2f} "
            f"{ref[t, 0] * 1e3:8.2f},{ref[t, 1] * 1e3:8.2f} "
            f"{np.linalg.norm(tip[t, :2] - ref[t, :2]) * 1e3:6.2f} "
            f"{(tip[t, 2] - paper_z) * 1e3:7.2f} {(ref[t, 2] - paper_z) * 1e3:7.2f} {ratio:11.2f}"
            f" {stroke_T[t]:6d} {int(press_T[t]):5d}"
        )
    down = tip[:, 2] < paper_z
    print(f"pen down (tip below the paper) at {int(down.sum())} of {steps} steps; expert plans "
          f"{int(plan.pen_down_T.sum())}")  # fmt: skip
    # A hop: within one unbroken press, the tip back above the paper after it had touched it
    # (the steps of the descent, pressing but not yet down, are not hops).
    touched = np.zeros(steps, bool)
    for t in range(steps):
        touched[t] = press_T[t] and (down[t] or (t > 0 and touched[t - 1]))
    hops = np.nonzero(touched & (tip[:, 2] > paper_z + 0.0005))[0]
    print(f"hops (pressing, tip > 0.5 mm above the paper): {len(hops)} steps {hops.tolist()[:20]}")
    quat = np.asarray(obs_T.pose_7[:, 3:], np.float64)
    dot = np.abs(np.sum(quat * target_Tx7[:, 3:], axis=1))
    turn = np.degrees(2 * np.arccos(np.minimum(dot, 1.0)))
    print(f"largest target turn from the measured orientation: {turn.max():.2f} deg at step "
          f"{int(turn.argmax())} (cap {PlannerRules().max_turn_deg:.1f})")  # fmt: skip


if __name__ == "__main__":
    main()
