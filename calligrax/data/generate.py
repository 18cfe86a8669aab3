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
resumes), unless `--force`. A folder never mixes kinds of demonstrations (plain, DART of
another noise or feedback expert): files of another kind are refused, or with `--force`
replaced where this command makes them.

With `--noise MM` (and `--holds RATE`) the demonstrations are DART's (docs/decisions.md#dart):
the expert executes its own label plus a smooth x-y drift of that std and stalls
(`task.dart`), and what is recorded as the command is its label of the state the pen is in
(`task.feedback`), not what was executed. Each execution starts from the arm's
initial joints perturbed as in evaluation (`--start`, the pose scale; seed = the style seed),
and a noise-free replay of each plan from home first gives the expert its reference tips. The
metadata key "dart_noise" records the noise.

    python -m calligrax.demos --noise 2 --holds 0.02 --out data/demos_dart
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import calligrax
from calligrax import io, resources
from calligrax.data import demo as data_demo
from calligrax.data import folders, recordings
from calligrax.errors import ConfigError, RecordingError
from calligrax.task import dart, expert, feedback, glyphs
from calligrax.world import cell, ink, scene
from calligrax.world import engine as world_engine

DEFAULT_CHARACTERS = resources.DEFAULT_CHARACTERS
DEFAULT_PER_CHARACTER = 20
DEFAULT_OUT = "data/demos"
DART_LENGTH = 1.5
"""A DART episode runs up to this many times its plan's length (stalls and corrections delay
it); it ends where the expert's phase reaches the plan's last step."""


MAX_PER_CHARACTER = 1000
"""Demonstrations of one character at most: `style_seed` is unique below it."""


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
    noise: dart.NoiseConfig = dart.NoiseConfig(),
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
      noise: DART's injected noise (none: the expert's own execution).

    Returns:
      The MCAP paths, in character then index order.
    """
    if not 1 <= per_character <= MAX_PER_CHARACTER:
        raise ConfigError(
            f"--per-character {per_character}: must be in [1, {MAX_PER_CHARACTER}] (the style "
            "seeds of one character's demonstrations, `style_seed`)"
        )
    chars = list(dict.fromkeys(characters))  # unique, in order
    if not chars:
        raise ConfigError("--characters is empty: give one or more characters, e.g. 一人")
    glyph_of = {c: glyphs.load_glyph(c) for c in chars}  # fails early on an unknown character
    out = io.check_writable_dir(out, "--out")
    model = engine.model if engine is not None else scene.load_model()
    start_tip = cell.home_tip(model)
    paper_z = cell.paper_z(model)
    paper_xy = tuple(float(v) for v in model.body_pos[scene.scene_ids(model).paper_body][:2])
    physics = world_engine.physics_meta(
        model, engine.cfg if engine else world_engine.RolloutConfig()
    )
    paths = []
    todo: list[tuple[str, int, Path]] = []
    want = kind_of_noise(noise, physics)
    other = []  # requested files of another kind
    for c in chars:
        for i in range(per_character):
            path = data_demo.demo_path(out, c, i)
            paths.append(path)
            kind = _kind(path)
            if kind is not None and kind != want:
                other.append((path, kind))
            if force or kind != want:  # missing, unreadable (None) or of another kind
                todo.append((c, i, path))
    _refuse_mixing(out, set(paths), other, want, force)
    if not todo:
        return paths
    engine = engine or world_engine.Engine(model)
    plan_of = {
        (c, i): expert.plan(
            glyph_of[c], box, expert.sample_style(style_seed(c, i)), start_tip_3=start_tip,
            paper_z=paper_z,
        )
        for c, i, _ in todo
    }  # fmt: skip
    # Every character's plans padded to the longest of all: one state shape, one compilation
    # (a compilation per character would cost about a minute each on the 2-core CPU).
    length = max(p.num_steps for p in plan_of.values())
    bar = tqdm(total=len(todo), desc="demonstrations", unit="demo", disable=not progress)
    for c in chars:
        batch = [(i, p) for (cc, i, p) in todo if cc == c]
        if not batch:
            continue
        plans = [plan_of[c, i] for i, _ in batch]
        seeds = np.asarray([style_seed(c, i) for i, _ in batch], np.int32)
        pert = engine.perturbations(seeds, 0.0, 0.0)
        t0 = time.perf_counter()
        if noise.any:
            result, labels = dart_rollout(engine, plans, seeds, pert, noise, progress)
        else:
            result = engine.rollout(
                world_engine.expert_planner, world_engine.expert_state(plans, length=length),
                pert, max(p.num_steps for p in plans), progress=progress,
            )  # fmt: skip
            labels = [(command_Tx7(result, b, p), p.pen_down_T) for b, p in enumerate(plans)]
        for b, ((i, path), plan) in enumerate(zip(batch, plans)):
            command, pen_down = labels[b]
            T = len(command)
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
                    "expert_pose_Tx7": json.dumps(np.round(command, 7).tolist()),
                    "expert_pen_down_T": data_demo.flags_text(pen_down),
                    "rollout_seconds": f"{time.perf_counter() - t0:.2f}",
                    "physics": physics,
                    **noise_meta(noise),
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


def references(engine, plans, pert, length: int, progress: bool = False) -> feedback.Reference:
    """The plans' noise-free replay under `pert` without its tracking noise, as the feedback
    expert's references (leading axis B), padded to `length` steps."""
    quiet = dataclasses.replace(
        pert, tracking_noise_std=np.zeros_like(np.asarray(pert.tracking_noise_std))
    )
    t_max = max(p.num_steps for p in plans)
    replay = engine.rollout(
        world_engine.expert_planner, world_engine.expert_state(plans), quiet, t_max,
        progress=progress,
    )  # fmt: skip
    measured_BxTx7 = world_engine.pad_plans(
        [replay.pose_BxTx7[b, : p.num_steps] for b, p in enumerate(plans)], length
    )
    return feedback.Reference(
        pose_Tx7=jnp.asarray(world_engine.pad_plans([p.pose_Tx7 for p in plans], length)),
        down_T=jnp.asarray(
            world_engine.pad_plans([p.pen_down_T[:, None] for p in plans], length)[..., 0] > 0
        ),
        tip_Tx3=jnp.asarray(measured_BxTx7[..., :3]),
        quat_Tx4=jnp.asarray(measured_BxTx7[..., 3:]),
        press=jnp.asarray([p.style.press_depth for p in plans], jnp.float32),
        last=jnp.asarray([p.num_steps - 1 for p in plans], jnp.int32),
    )


def dart_rollout(engine, plans, seeds, pert, noise: dart.NoiseConfig, progress: bool):
    """DART episodes of `plans`: the rollout and, per plan, (command_Tx7, pen_down_T), the
    expert's labels aligned as `command_Tx7`'s, cut where it sends the plan's last command.
    The execution starts from `pert`'s joints plus the seed's initial-joint offset at
    `noise.start_scale`; the reference replays from `pert`'s own."""
    t_long = int(np.ceil(DART_LENGTH * max(p.num_steps for p in plans)))
    refs = references(engine, plans, pert, t_long, progress)
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(DART_KEY), s))(jnp.asarray(seeds))
    start = np.stack([p.pose_Tx7[0] for p in plans])
    state = dart.initial_state(refs, keys, start, noise, engine.cfg.control_hz)
    scale = noise.start_scale if noise.any else 0.0
    joints = engine.perturbations(seeds, 0.0, scale, ("initial_joints",)).qpos0_offset_7
    executed = dataclasses.replace(pert, qpos0_offset_7=jnp.asarray(pert.qpos0_offset_7) + joints)
    result = engine.rollout(dart.planner, state, executed, t_long, progress=progress)
    labels = []
    for b, p in enumerate(plans):
        # Row j holds the label of step j - 1; the plan's last command is sent from phase last - 1.
        done = 1 + np.flatnonzero(result.trace.phase[b, 1:] >= p.num_steps - 2)
        T = int(done[0]) + 1 if len(done) else t_long
        command = result.trace.pose_7[b, :T].astype(np.float64)
        command[0] = p.pose_Tx7[0]
        down = result.trace.down[b, :T].copy()
        down[0] = p.pen_down_T[0]
        labels.append((command, down))
    return result, labels


DART_KEY = 0xDA27
"""Root of the DART noise keys (folded with the style seed)."""


def noise_meta(noise: dart.NoiseConfig) -> dict[str, str]:
    """The metadata that says a demonstration is DART's ({} for the expert's own)."""
    if not noise.any:
        return {}
    return {
        "dart_noise": json.dumps(dataclasses.asdict(noise)),
        "feedback": feedback.meta(),
    }


def kind_of_noise(noise: dart.NoiseConfig, physics: str) -> folders.Kind:
    """The kind (`folders.kind_of`) of the demonstrations `noise` makes under `physics`
    (`world.engine.physics_meta`)."""
    meta = noise_meta(noise)
    return meta.get("dart_noise"), meta.get("feedback"), physics


def _kind(path: Path) -> folders.Kind | None:
    """The kind of an existing demonstration that reads (None: missing or unreadable)."""
    if not path.exists():
        return None
    try:
        return folders.kind_of(recordings.read_demo(path))
    except RecordingError:
        return None


def _refuse_mixing(out: Path, requested: set[Path], other: list, want, force: bool) -> None:
    """Refuses to leave a folder of mixed kinds: requested files of another kind unless
    `force` (they are replaced), any other file of another kind always."""
    stray = [(p, kind) for p in sorted(out.glob("*.mcap")) if p not in requested
             and (kind := _kind(p)) is not None and kind != want]  # fmt: skip
    if stray:
        path, kind = stray[0]
        raise ConfigError(
            f"--out {out} holds {len(stray)} demonstration(s) of another kind that this command "
            f"does not make (e.g. {path.name}: {folders.describe_kind(kind)}; this command makes "
            f"{folders.describe_kind(want)}): choose another --out, or move them away"
        )
    if other and not force:
        path, kind = other[0]
        raise ConfigError(
            f"--out {out} holds {len(other)} of these demonstrations made another way (e.g. "
            f"{path.name}: {folders.describe_kind(kind)}; this command makes "
            f"{folders.describe_kind(want)}): pass --force to replace them, or choose another --out"
        )
