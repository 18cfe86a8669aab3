"""DAgger: the policy writes, the expert labels every state it visits, and the policy trains on.

After the first `TrainConfig.steps`, each of `dagger.rounds` rounds (docs/decisions.md#dagger):

1. rolls out the newest checkpoint's policy in the batched engine for `dagger.episodes`
   perturbed seeds per character (`dagger_seed`: far above evaluation's seeds), with the
   run's planner rules (`TrainConfig.rules`, evaluation's too): the policy's commands are
   executed;
2. labels every visited state with the expert (`task.feedback`, on the reference of its
   nominal plan's noise-free replay, its phase kept within the stroke the policy's stroke
   clock shows: `guide_window`) and writes each episode as a recording under
   `<run>/dagger/round<r>/` (the expert's command and pen as the targets, the policy's own
   press decisions as the flags the stroke clock counts, as it counted them online);
3. trains `dagger.steps_per_round` more steps on the demonstrations plus every round's
   recordings so far (the first run's normalization kept).

A round whose recordings are complete is not rolled out again, and training resumes from the
run's newest checkpoint, so an interrupted run continues where it stopped.

Round r's rollouts score the policy that round r - 1 trained (round 1's, the plain one). After
the last round's updates one more rollout, round `rounds + 1`, scores the final policy, and
the run chooses the checkpoint whose rollouts completed most (`choose`; ties to the later):
`<run>/best.json`, the policy `calligrax.eval` and `calligrax.write` take from the run folder
(docs/decisions.md#dagger-choice). Its recordings are the next round's, were the run extended.

The loop over the rounds, around the plain training loop, is `calligrax.train.rounds`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import calligrax
from calligrax import io
from calligrax.data import demo as data_demo
from calligrax.data import folders, generate, recordings
from calligrax.errors import ConfigError
from calligrax.policy import planner as policy_planner
from calligrax.policy import strokes
from calligrax.task import expert, feedback, glyphs, metrics
from calligrax.train import checkpoint
from calligrax.train.config import TrainConfig
from calligrax.world import engine as world_engine
from calligrax.world import episodes, perturb, scene

SEED_BASE = perturb.EVAL_SEED_LIMIT
"""DAgger's perturbation seeds start where evaluation's end (`dagger_seed`)."""
INDEX_BASE = 1000
"""Recording index of round r, episode j: r * INDEX_BASE + j (above any demonstration's)."""
COMPLETE = "complete.json"


def dagger_seed(round_: int, char_index: int, episode: int) -> int:
    """The perturbation seed of one DAgger episode: distinct per round (< 100), character
    (< 100) and episode (< 1000), below the demonstrations' (codepoint x 1000 + index, from
    12 353 000 for the first kana)."""
    if not (0 <= round_ < 100 and 0 <= char_index < 100 and 0 <= episode < 1000):
        raise ConfigError(
            f"DAgger seed of round {round_}, character {char_index}, episode {episode}: "
            "rounds, characters and episodes must stay below 100, 100 and 1000"
        )
    return SEED_BASE + round_ * 100_000 + char_index * 1000 + episode


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trace:
    """What a labeled rollout records per step: the expert's label and what the policy did.

    Attributes:
      label: the expert's command, pen and phase (`feedback.Label`).
      clock_down: the press decision the policy's stroke clock counts (the executed one).
    """

    label: feedback.Label
    clock_down: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StrokeSpans:
    """The plan's steps per turn of its own stroke clock (`strokes.count_strokes` of its pen
    flags; S + 1 turns, the last after the final stroke), int32 (S + 1,) each.

    Attributes:
      lo_S, hi_S: the first and last plan step of the turn.
      press_S: the turn's first pressed step (hi + 1 where it has none).
      end_S: the turn's last pressed step (hi where it has none).
    """

    lo_S: jax.Array
    hi_S: jax.Array
    press_S: jax.Array
    end_S: jax.Array


def stroke_spans(pen_down_T) -> StrokeSpans:
    """`StrokeSpans` of a plan's pen flags (what the stroke clock counts on its own run)."""
    down = np.asarray(pen_down_T, bool)
    index_T = strokes.count_strokes(down).index
    lo, hi, first, end = [], [], [], []
    for s in range(int(index_T[-1]) + 1):
        steps = np.flatnonzero(index_T == s)
        pressed = steps[down[steps]]
        lo.append(steps[0])
        hi.append(steps[-1])
        first.append(pressed[0] if pressed.size else steps[-1] + 1)
        end.append(pressed[-1] if pressed.size else steps[-1])
    return StrokeSpans(*(jnp.asarray(np.asarray(a), jnp.int32) for a in (lo, hi, first, end)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LabeledState:
    """`labeled_planner`'s state (one seed): the policy's, the expert's, the trace.

    spans: None, or the plan's `StrokeSpans`: the expert labels within the stroke the
    policy's stroke clock shows it (a stroke-guided policy; docs/decisions.md#dagger).
    """

    policy: policy_planner.PlannerState
    expert: feedback.PlannerState
    trace: Trace
    spans: StrokeSpans | None = None


def guide_window(spans: StrokeSpans, clock: strokes.StrokeClock, phase):
    """(lo, hi, phase): the plan steps of the clock's stroke, and the expert's last phase
    with a stroke the clock has not seen written sent back to its start: the phase is past the
    turn's last press while the clock saw no press of `INPUT_RULES.min_down_steps` steps and
    the pen is up (the learner skipped or cut short the stroke its guide shows)."""
    s = jnp.minimum(clock.index, spans.lo_S.shape[0] - 1)
    redo = (clock.wrote == 0) & (clock.down_steps == 0) & (phase > spans.end_S[s])
    return spans.lo_S[s], spans.hi_S[s], jnp.where(redo, spans.press_S[s] - 1, phase)


def labeled_planner(policy) -> jax.tree_util.Partial:
    """An engine planner that executes the policy's command and traces the expert's label of
    every state (within the stroke the policy's clock shows, where the state has `spans`); the
    policy is its argument, so every round's checkpoint shares one compilation."""
    return jax.tree_util.Partial(_labeled_step, policy)


def _labeled_step(policy, state: LabeledState, obs):
    """`labeled_planner`'s step."""
    target, ps = policy(state.policy, obs)
    if state.spans is None:
        _, es = feedback.planner(state.expert, obs)
    else:
        lo, hi, phase = guide_window(state.spans, ps.clock, state.expert.phase)
        expert_in = dataclasses.replace(state.expert, phase=phase)
        _, es = feedback.planner(expert_in, obs, window=(lo, hi))
    trace = Trace(es.trace, ps.pen_down)
    return target, dataclasses.replace(state, policy=ps, expert=es, trace=trace)


@functools.lru_cache(maxsize=4)
def references(engine: world_engine.Engine, chars: str, box: glyphs.WritingBox):
    """The expert's nominal plans of `chars` and their noise-free replays (`feedback.Reference`,
    leading axis: the characters, padded to the longest plan); every round's are the same, so
    they are replayed once per engine."""
    model = engine.model
    plans = [episodes.reference_plan(model, glyphs.load_glyph(c), box) for c in chars]
    pert = engine.perturbations(np.zeros(len(plans), np.int64), 0.0, 0.0)
    length = max(p.num_steps for p in plans)
    return plans, generate.references(engine, plans, pert, length)


def _spans(plans: list[expert.Plan]) -> StrokeSpans:
    """The plans' `StrokeSpans`, stacked (leading axis: the plans), each padded to the most
    turns with its last (the clock's index is clamped to it: `guide_window`)."""
    spans = [stroke_spans(p.pen_down_T) for p in plans]
    turns = max(len(sp.lo_S) for sp in spans)

    def pad(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], turns - len(x))])

    return jax.tree.map(lambda *xs: jnp.stack([pad(x) for x in xs]), *spans)


def rollout_round(
    engine: world_engine.Engine,
    ckpt: checkpoint.Checkpoint,
    cfg: TrainConfig,
    round_: int,
    out: Path,
    progress: bool = True,
) -> list[Path]:
    """Rolls out `ckpt`'s policy for one round, every character's episodes together
    (`world.episodes.rollout`), labels it, and writes the recordings to `out`
    (`<codepoint>_<index>.mcap`, then `complete.json` with the policy's completion per
    character, as evaluation scores it). Returns their paths."""
    dcfg = cfg.dagger
    model_cfg = ckpt.config.model
    chars = cfg.data.characters
    box = glyphs.WritingBox()
    policy = policy_planner.make_planner(
        ckpt.policy_params, model_cfg, ckpt.norm, engine.cfg.control_hz, rules=cfg.rules
    )
    planner = labeled_planner(policy)
    slots = strokes.guide_slots(chars, model_cfg.stroke_guide)
    out.mkdir(parents=True, exist_ok=True)
    n = dcfg.episodes
    plans, refs_C = references(engine, chars, box)
    char_B = np.repeat(np.arange(len(chars)), n)  # character-major: character c's n episodes
    episode_B = np.tile(np.arange(n), len(chars))
    seeds = np.asarray(
        [dagger_seed(round_, int(c), int(j)) for c, j in zip(char_B, episode_B, strict=True)],
        np.int64,
    )
    pert = engine.perturbations(seeds, dcfg.lighting_scale, dcfg.pose_scale)
    _, paper_xy_Bx2, _ = engine.paper_places(pert)  # each episode's moved sheet
    stacks = [policy_planner.guide_stack(model_cfg, c, slots) for c in chars]
    ps = policy_planner.initial_state(
        model_cfg, *(np.stack([stacks[c][k] for c in char_B]) for k in range(4))
    )
    refs = jax.tree.map(lambda x: x[char_B], refs_C)
    start = np.stack([plans[c].pose_Tx7[0] for c in char_B])
    es = feedback.initial_state(refs, start)
    spans = None
    if model_cfg.stroke_guide:
        spans = jax.tree.map(lambda x: x[char_B], _spans(plans))
    state = LabeledState(
        policy=ps, expert=es, trace=Trace(es.trace, jnp.zeros(len(seeds), bool)), spans=spans
    )
    steps_B = np.asarray([episodes.episode_steps(plans[c]) for c in char_B])
    t0 = time.perf_counter()
    if progress:
        print(f"dagger round {round_}: {len(seeds)} episodes", file=sys.stderr)
    result = episodes.rollout(engine, planner, state, pert, steps_B, progress=progress).rollout
    paths = []
    canvases: dict[str, list[np.ndarray]] = {c: [] for c in chars}
    bar = tqdm(total=len(seeds), desc=f"dagger round {round_}: recording", unit="episode",
               disable=not progress)  # fmt: skip
    for b, (c, j) in enumerate(zip(char_B, episode_B, strict=True)):
        char = chars[c]
        path = data_demo.demo_path(out, char, round_ * INDEX_BASE + int(j))
        canvas = episodes.writing_box(result.canvas_BxHxW[b], box, paper_xy_Bx2[b], engine.cfg.ink)
        demo = _recording(result, b, int(steps_B[b]), char, int(seeds[b]), plans[c], dcfg,
                          round_, box, canvas, engine, t0)  # fmt: skip
        recordings.write_demo(path, demo)
        canvases[char].append(canvas)
        paths.append(path)
        bar.update(1)
    bar.close()
    completed = {c: f"{_completed(c, canvases[c], box)}/{n}" for c in chars}
    io.write_json(
        out / COMPLETE,
        {"round": round_, "step": ckpt.step, "completed": completed,
         "recordings": [p.name for p in paths]},
    )  # fmt: skip
    if progress:
        print(f"dagger round {round_}: the policy completed " + ", ".join(
            f"{c} {v}" for c, v in completed.items()))  # fmt: skip
    return paths


def _completed(char: str, canvases: list[np.ndarray], box: glyphs.WritingBox) -> int:
    """How many of a character's writing boxes complete it (the glyph's reference built once)."""
    glyph = glyphs.load_glyph(char)
    ref = metrics.glyph_reference(glyph, canvases[0].shape[0], box.size)
    return sum(
        metrics.score_canvas(c, glyph, box.size, reference=ref)["completion"] for c in canvases
    )


def _recording(result, j, T, char, seed, plan, dcfg, round_, box, canvas, engine, t0):
    """Episode j's first T steps as a `data_demo.Demo` (row k's targets: the label of step
    k - 1), its final writing box `canvas`."""
    command = result.trace.label.pose_7[j, :T].astype(np.float64)
    command[0] = plan.pose_Tx7[0]
    down = result.trace.label.down[j, :T].copy()
    clock = result.trace.clock_down[j, :T].copy()
    down[0] = clock[0] = False

    return data_demo.Demo(
        char=char,
        style_seed=-1,
        perturbation_seed=seed,
        lighting_scale=dcfg.lighting_scale,
        pose_scale=dcfg.pose_scale,
        control_hz=engine.cfg.control_hz,
        pose_Tx7=result.pose_BxTx7[j, :T].astype(np.float32),
        image_TxHxWx3=result.image_BxTxHxWx3[j, :T],
        qpos_Tx7=result.qpos_BxTx7[j, :T].astype(np.float32),
        compression_T=result.compression_BxT[j, :T].astype(np.float32),
        canvas_HxW=canvas,
        version=calligrax.__version__,
        extra={
            "box_center_xy": json.dumps(list(box.center_xy)),
            "box_size_m": repr(box.size),
            "physics": world_engine.physics_meta(engine.model, engine.cfg),
            "expert_pose_Tx7": json.dumps(np.round(command, 7).tolist()),
            "expert_pen_down_T": data_demo.flags_text(down),
            "clock_pen_down_T": data_demo.flags_text(clock),
            "dagger": json.dumps({"round": round_, "seed": seed}),
            "feedback": feedback.meta(),
            "rollout_seconds": f"{time.perf_counter() - t0:.2f}",
        },
    )


def make_engine() -> world_engine.Engine:
    """The engine of the rollouts: the scene, recording the camera frames."""
    return world_engine.Engine(scene.load_model(), world_engine.RolloutConfig())


def round_dir(run_dir: Path, round_: int) -> Path:
    return Path(run_dir) / "dagger" / f"round{round_}"


def round_starts(cfg: TrainConfig) -> tuple[int, ...]:
    """The steps of the policies rounds 1 .. rounds + 1 roll out: the plain run's end, then each
    round's (the last one the final step). Empty without rounds."""
    rounds, per_round = cfg.dagger.rounds, cfg.dagger.steps_per_round
    if not rounds:
        return ()
    base = cfg.steps - rounds * per_round
    return tuple(base + r * per_round for r in range(rounds + 1))


def choose_step(scores: dict[int, int]) -> int:
    """The step whose policy completed most episodes (`scores`: step -> completed); ties go to
    the later step, the one trained on more of its own states."""
    if not scores:
        raise ValueError("no scored checkpoint to choose from")
    return max(scores, key=lambda step: (scores[step], step))


def choose(run_dir: Path, cfg: TrainConfig) -> dict:
    """Chooses a finished DAgger run's policy from its rounds' rollouts (rounds 1 .. rounds + 1,
    each complete) and writes it to `<run>/best.json`; returns what it wrote."""
    scores, completed, totals = {}, {}, {}
    for r, step in enumerate(round_starts(cfg), start=1):
        meta = json.loads((round_dir(run_dir, r) / COMPLETE).read_text())
        counts = [tuple(map(int, v.split("/"))) for v in meta["completed"].values()]
        scores[step], totals[step] = sum(k for k, _ in counts), sum(n for _, n in counts)
        completed[str(step)] = f"{scores[step]}/{totals[step]}"
    step = choose_step(scores)
    lo, hi = metrics.wilson_interval(scores[step], totals[step])
    best = {
        "step": step,
        "checkpoint": checkpoint.checkpoint_dir(run_dir, step).name,
        "completion": round(scores[step] / totals[step], 4),
        "wilson95": [round(lo, 4), round(hi, 4)],
        "completed": completed,
        "why": "the checkpoint whose DAgger rollouts (perturbed seeds disjoint from "
        "evaluation's, scored as evaluation scores completion) completed most episodes; "
        "ties to the later",
    }
    io.write_json(Path(run_dir) / checkpoint.BEST_FILE, best)
    return best


def round_recordings(run_dir: Path, round_: int, chars: str) -> list[tuple[str, int, object]]:
    """(character, index, demo) of a complete round's recordings, read and checked."""
    folder = round_dir(run_dir, round_)
    meta = json.loads((folder / COMPLETE).read_text())
    out = []
    for name in meta["recordings"]:
        demo = folders.read_checked(folder / name)
        if demo.char not in chars:
            raise ConfigError(f"{folder / name}: holds {demo.char!r}, not one of {chars!r}")
        out.append((demo.char, int(name.split("_")[1].split(".")[0]), demo))
    return out
