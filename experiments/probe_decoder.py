"""What a stroke-guided policy's prediction depends on, at one state of its own closed loop.

    python experiments/probe_decoder.py runs/<run> --character あ --step 200

Rolls the checkpoint's policy out under the nominal condition (one seed, no perturbation) to
`--step`, replays the planner to that step to get its state (window, stroke clock), and then
asks the policy for its next move from that state again with one input changed at a time:
the time input (as if that many steps of the stroke's turn had passed), a fresh window (no
history), each guide slot, and the episode's first camera frame (blank paper). Each line is
the predicted in-plane motion in mm and the pen logit. An input whose changes do not move
the prediction is one the policy does not use there.

Why it exists: the make-train policy stood still, pressed, at the start of あ's third stroke
for 150 steps. Probed there, its motion did not change with the time, the window or the
image; only the guide did. The decoder had learned a field over position and guide alone.
(a switch that fed the time to the decoders directly, `removed-time-skip` in docs/decisions.md, came of it, and did not
help.)
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from diagnose_closed_loop import nominal_rollout  # the sibling script (experiments/)

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.policy import model, normalize, planner, strokes
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a run folder or a ckpt_* folder")
    parser.add_argument("--character", default="あ")
    parser.add_argument("--step", type=int, default=200, help="the control step to probe")
    parser.add_argument(
        "--times", default="0,5,10,20,30,40,60", help="turn steps to try, comma-separated"
    )
    args = parser.parse_args()
    if args.step < 1:
        parser.error(f"--step {args.step}: must be >= 1")

    ckpt = checkpoint.load_checkpoint(args.checkpoint)
    cfg, norm, params = ckpt.config.model, ckpt.norm, ckpt.params
    if not cfg.stroke_guide:
        parser.error(f"{args.checkpoint}: not a stroke-guided policy (ModelConfig.stroke_guide)")
    engine = world_engine.Engine(scene.load_model(), world_engine.RolloutConfig(record_images=True))
    hz = engine.cfg.control_hz
    agent, obs_T, state0 = nominal_rollout(ckpt, engine, args.character, args.step + 1)
    state = jax.lax.scan(
        lambda s, o: (agent.planner(s, o)[1], None),
        state0,
        jax.tree.map(lambda x: x[: args.step], obs_T),
    )[0]
    obs = jax.tree.map(lambda x: x[args.step], obs_T)
    clock = strokes.advance(state.clock, state.pen_down, obs.step)
    turn = int(strokes.clock_steps(clock, obs.step))
    slot_now = int(min(int(clock.index), state.guides_SxGxG.shape[0] - 1))

    @jax.jit
    def predict(window, slot, turn_steps, image):
        seconds = turn_steps.astype(jnp.float32) / hz
        view = planner.stroke_view(cfg, norm, state, clock, slot, obs)  # as the planner's
        mo = planner.model_observation(
            norm,
            dataclasses.replace(obs, image_HxWx3=image),
            view.guide_GxG,
            seconds,
            view.glimpse_GxG,
        )
        pose_n_7, logit, _ = model.policy_step(params, cfg, window, mo)
        return normalize.pose_out(norm, pose_n_7)[:3] - obs.pose_7[:3], logit

    def line(label, window=state.window, slot=slot_now, turn_steps=turn, image=obs.image_HxWx3):
        d_3, logit = predict(window, jnp.int32(slot), jnp.int32(turn_steps), image)
        d_3 = np.asarray(d_3) * 1e3
        print(
            f"{label:<22} dx {d_3[0]:6.2f}  dy {d_3[1]:6.2f}  |dxy| {np.hypot(*d_3[:2]):5.2f}"
            f"  dz {d_3[2]:6.2f}  pen logit {float(logit):6.2f}"
        )

    fields = {f.name: int(getattr(clock, f.name)) for f in dataclasses.fields(clock)}
    tip_mm = np.asarray(obs.pose_7[:3]) * 1e3
    print(f"step {args.step}: tip {np.round(tip_mm, 2)} mm, clock {fields}, {turn} turn steps")
    line("as observed")
    for t in (int(s) for s in args.times.split(",")):
        line(f"time: {t} turn steps", turn_steps=t)
    line("a fresh window", window=model.init_window_state(cfg))
    for s in range(state.guides_SxGxG.shape[0]):
        line(f"guide slot {s}", slot=s)
    line("image of step 0", image=obs_T.image_HxWx3[0])


if __name__ == "__main__":
    main()
