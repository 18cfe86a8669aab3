"""Expert demonstrations through the batched MJX engine, recorded to MCAP.

    python -m calligrax.demos --characters 一人あ永書 --per-character 20 --out data/demos

Each demonstration is the scripted expert writing one character in its own style (style
seed `codepoint * 1000 + index`) under the nominal condition (both scales 0; the arm's
tracking noise drawn from perturbation seed = the style seed, far above evaluation's seeds
0..63), pressing by feel (`calligrax.task.press`), executed by
`calligrax.world.engine.Engine` — the same world, IK, servo, ink and camera that closed-loop
evaluation uses. The recorded expert command (metadata `expert_pose_Tx7`) is what the expert
commanded, its heights pressed by feel. The demonstrations of one character run as one batch.
Files are written atomically; existing valid files are kept (so an interrupted run
resumes), unless `--force`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

import calligrax
from calligrax import cli, io
from calligrax.data import demo as data_demo
from calligrax.data import recordings
from calligrax.errors import ConfigError, RecordingError
from calligrax.task import expert, glyphs
from calligrax.world import cell, ink, scene
from calligrax.world import engine as world_engine

DEFAULT_CHARACTERS = "一人あ永書"
DEFAULT_PER_CHARACTER = 20
DEFAULT_OUT = "data/demos"


def style_seed(char: str, index: int) -> int:
    """The style seed of demonstration `index` of `char` (unique per character and index)."""
    return ord(char) * 1000 + index


def generate(
    characters: str = DEFAULT_CHARACTERS,
    per_character: int = DEFAULT_PER_CHARACTER,
    out: str | Path = DEFAULT_OUT,
    force: bool = False,
    progress: bool = True,
    box: glyphs.WritingBox = glyphs.WritingBox(),
    engine: world_engine.Engine | None = None,
) -> list[Path]:
    """Generates the missing demonstrations and returns the paths of all requested ones.

    Args:
      characters: the characters, as one string.
      per_character: demonstrations per character.
      out: output directory.
      force: regenerate files that already exist.
      progress: show progress bars.
      box: the writing box.
      engine: a prebuilt engine (tests pass a small one).

    Returns:
      The MCAP paths, in character then index order.
    """
    if per_character < 1:
        raise ConfigError(f"--per-character {per_character}: must be at least 1")
    chars = list(dict.fromkeys(characters))  # unique, in order
    if not chars:
        raise ConfigError("--characters is empty: give one or more characters, e.g. 一人")
    glyph_of = {c: glyphs.load_glyph(c) for c in chars}  # fails early on an unknown character
    out = io.check_writable_dir(out, "--out")
    model = engine.model if engine is not None else scene.load_model()
    start_tip = cell.home_tip(model)
    paper_z = cell.paper_z(model)
    paper_xy = tuple(float(v) for v in model.body_pos[scene.scene_ids(model).paper_body][:2])
    paths = []
    todo: list[tuple[str, int, Path]] = []
    for c in chars:
        for i in range(per_character):
            path = data_demo.demo_path(out, c, i)
            paths.append(path)
            if force or not _valid(path):
                todo.append((c, i, path))
    if not todo:
        return paths
    engine = engine or world_engine.Engine(model)
    bar = tqdm(total=len(todo), desc="demonstrations", unit="demo", disable=not progress)
    for c in chars:
        batch = [(i, p) for (cc, i, p) in todo if cc == c]
        if not batch:
            continue
        plans = [
            expert.plan(
                glyph_of[c],
                box,
                expert.sample_style(style_seed(c, i)),
                start_tip_3=start_tip,
                paper_z=paper_z,
            )
            for i, _ in batch
        ]
        t_max = max(p.num_steps for p in plans)
        state = world_engine.expert_state(plans)
        seeds = np.asarray([style_seed(c, i) for i, _ in batch], np.int32)
        pert = engine.perturbations(seeds, 0.0, 0.0)
        t0 = time.perf_counter()
        result = engine.rollout(world_engine.expert_planner, state, pert, t_max, progress=progress)
        for b, ((i, path), plan) in enumerate(zip(batch, plans)):
            T = plan.num_steps
            canvas = ink.box_image(
                result.canvas_BxHxW[b], box.center_xy, box.size, paper_xy, engine.cfg.ink
            )
            demo = data_demo.Demo(
                char=c,
                style_seed=style_seed(c, i),
                perturbation_seed=style_seed(c, i),
                lighting_scale=0.0,
                pose_scale=0.0,
                control_hz=engine.cfg.control_hz,
                pose_Tx7=result.pose_BxTx7[b, :T].astype(np.float32),
                image_TxHxWx3=result.image_BxTxHxWx3[b, :T],
                qpos_Tx7=result.qpos_BxTx7[b, :T].astype(np.float32),
                compression_T=result.compression_BxT[b, :T].astype(np.float32),
                canvas_HxW=canvas,
                version=calligrax.__version__,
                extra={
                    "box_center_xy": json.dumps(list(box.center_xy)),
                    "box_size_m": repr(box.size),
                    "style": json.dumps({k: v for k, v in vars(plan.style).items() if k != "seed"}),
                    "expert_pose_Tx7": json.dumps(
                        np.round(command_Tx7(result, b, plan), 7).tolist()
                    ),
                    "expert_pen_down_T": "".join("1" if d else "0" for d in plan.pen_down_T),
                    "rollout_seconds": f"{time.perf_counter() - t0:.2f}",
                },
            )
            recordings.write_demo(path, demo)
            bar.update(1)
    bar.close()
    return paths


def command_Tx7(result: world_engine.Rollout, b: int, plan: expert.Plan) -> np.ndarray:
    """What the expert commanded in episode b, aligned with its plan's steps: step 0 the
    plan's first pose, step k the target the planner sent at step k - 1 (the plan's pose k,
    its height pressed by feel)."""
    out = result.target_BxTx7[b, : plan.num_steps].astype(np.float64)
    out[0] = plan.pose_Tx7[0]
    return out


def _valid(path: Path) -> bool:
    if not path.exists():
        return False
    try:
        recordings.read_demo(path)
    except RecordingError:
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    """Records expert demonstrations to MCAP through the batched engine."""
    parser = cli.ArgumentParser(prog="python -m calligrax.demos", description=main.__doc__)
    parser.add_argument("--characters", default=DEFAULT_CHARACTERS, help="characters to write")
    parser.add_argument("--per-character", type=int, default=DEFAULT_PER_CHARACTER)
    parser.add_argument("--out", default=DEFAULT_OUT, help="output directory")
    parser.add_argument("--force", action="store_true", help="regenerate existing files")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    paths = generate(args.characters, args.per_character, args.out, args.force)
    size = sum(p.stat().st_size for p in paths)
    print(
        f"{len(paths)} demonstrations in {args.out} ({size / 2**20:.1f} MiB) "
        f"in {time.perf_counter() - t0:.0f} s"
    )
    return 0
