"""Benchmark: the episodes of a DAgger round on the CPU, one rollout at a time against two at once.

    python experiments/bench_concurrent.py [--checkpoint RUN] [--episodes 16] [--repeats 3]
        [--max-steps N] [--json out.json]

`calligrax.world.episodes.rollout` runs the default characters' episodes (`--episodes` per
character, perturbed, as a DAgger round: the policy of `--checkpoint`, default the scripted
expert's replay) in one rollout per length. It runs them once to compile, then `--repeats`
times each way in turn, with one rollout at a time and with `concurrent_rollouts` (two
threads on a CPU of two cores or more), and reports the median wall seconds, their ratio,
and whether the two give the same episodes bit for bit
(docs/decisions.md#cpu-rollout-threads). `--max-steps` caps every episode, for a quick run.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import numpy as np

import calligrax  # noqa: F401  (CPU XLA flag before jax starts)
from calligrax import _platform
from calligrax.eval import agents
from calligrax.task import glyphs
from calligrax.train import checkpoint
from calligrax.train.config import DataConfig
from calligrax.world import engine as world_engine
from calligrax.world import episodes, scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="a run folder or ckpt_* (default: the expert)")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per character")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    engine = world_engine.Engine(scene.load_model(), world_engine.RolloutConfig())
    chars = DataConfig().characters
    box = glyphs.WritingBox()
    if args.checkpoint:
        ckpt = checkpoint.load_checkpoint(args.checkpoint)
        agent = agents.policy_agent(
            ckpt.policy_params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, chars,
            ckpt.config.rules,
        )  # fmt: skip
    else:
        agent = agents.expert_agent(engine.model, box, chars)
    chars_B = [c for c in chars for _ in range(args.episodes)]
    steps_B = [
        episodes.episode_steps(episodes.reference_plan(engine.model, glyphs.load_glyph(c), box),
                               max_steps=args.max_steps)
        for c in chars_B
    ]  # fmt: skip
    pert = engine.perturbations(np.arange(len(chars_B)) + 10_000, 1.0, 1.0)
    state = agent.initial_state(chars_B)
    two = episodes.concurrent_rollouts(engine)
    counts = {"one at a time": 1, f"{two} at once": two}

    def run(workers: int) -> tuple[float, episodes.Episodes]:
        episodes.concurrent_rollouts = lambda engine: workers  # the one thing that differs
        t0 = time.perf_counter()
        done = episodes.rollout(engine, agent.planner, state, pert, steps_B)
        return time.perf_counter() - t0, done

    compile_s, _ = run(1)
    seconds: dict[str, list[float]] = {k: [] for k in counts}
    outs = {}
    for _ in range(args.repeats):
        for name, workers in counts.items():
            s, outs[name] = run(workers)
            seconds[name].append(s)
    a, b = (outs[k].rollout for k in counts)
    same = all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
        for f in ("pose_BxTx7", "qpos_BxTx7", "target_BxTx7", "canvas_BxHxW")
    )
    med = {k: statistics.median(v) for k, v in seconds.items()}
    one, many = med.values()
    result = {
        "machine": platform.processor() or platform.machine(),
        "cores": _platform.cpu_cores(),
        "device": str(jax.devices()[0].device_kind),
        "agent": agent.name if not args.checkpoint else str(args.checkpoint),
        "episodes": len(chars_B),
        "rollouts": len(episodes.rollout_groups(steps_B)),
        "control_steps": int(sum(steps_B)),
        "first_run_s": round(compile_s, 1),
        "seconds": {k: [round(x, 2) for x in v] for k, v in seconds.items()},
        "median_s": {k: round(v, 2) for k, v in med.items()},
        "speedup": round(one / many, 3),
        "bit_identical": same,
    }
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
