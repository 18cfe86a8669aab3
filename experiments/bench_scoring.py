"""Benchmark: scoring a character's episodes, one by one against `world.episodes.score_episodes`.

    python experiments/bench_scoring.py [--demos data/demos] [--characters 一人あ永書]
        [--episodes 128] [--repeats 3]

Per character, `--episodes` episodes built from the folder's demonstrations (their final
writing boxes and measured tip paths, cycled), scored twice (median of `--repeats`):

- `one by one`: `score_episode` per episode, the glyph's reference built for each, on one
  thread (how evaluation scored before docs/decisions.md#one-rollout);
- `score_episodes`: the reference built once, the episodes on `SCORING_THREADS` threads.

Both give the same scores (checked). Timings compare only within one output.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

import calligrax  # noqa: F401  (CPU XLA flag before jax starts)
from calligrax.data import demo as data_demo
from calligrax.data import recordings
from calligrax.task import glyphs
from calligrax.world import episodes, scene


def _median_s(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", default="data/demos")
    parser.add_argument("--characters", default="一人あ永書")
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    model, box = scene.load_model(), glyphs.WritingBox()
    paper_z = float(scene.PAPER_CENTER[2])
    print(f"{os.cpu_count()} cores, {episodes.SCORING_THREADS} scoring threads\n")
    print("| character | episodes | one by one s | score_episodes s | speed-up |")
    print("| --- | ---: | ---: | ---: | ---: |")
    totals = [0.0, 0.0]
    for char in dict.fromkeys(args.characters):
        glyph = glyphs.load_glyph(char)
        plan = episodes.reference_plan(model, glyph, box)
        demos = [recordings.read_demo(data_demo.demo_path(args.demos, char, i)) for i in range(5)]
        T = min(d.steps for d in demos)
        pick = [demos[b % len(demos)] for b in range(args.episodes)]
        boxes_BxNxN = np.stack([d.canvas_HxW for d in pick])
        tip_BxTx3 = np.stack([d.pose_Tx7[:T, :3] for d in pick]).astype(np.float64)
        paper_z_B = np.full(args.episodes, paper_z)

        def alone():
            return [
                episodes.score_episode(tip_BxTx3[b], boxes_BxNxN[b], glyph, plan, paper_z, box)
                for b in range(args.episodes)
            ]

        def together():
            return episodes.score_episodes(tip_BxTx3, boxes_BxNxN, glyph, plan, paper_z_B, box)

        t_alone, s_alone = _median_s(alone, args.repeats)
        t_together, s_together = _median_s(together, args.repeats)
        assert s_alone == s_together, f"{char}: the scores differ"
        totals[0] += t_alone
        totals[1] += t_together
        print(f"| {char} | {args.episodes} | {t_alone:.2f} | {t_together:.2f} | "
              f"{t_alone / t_together:.1f}x |")  # fmt: skip
    print(f"| all | | {totals[0]:.2f} | {totals[1]:.2f} | {totals[0] / totals[1]:.1f}x |")


if __name__ == "__main__":
    main()
