"""Benchmark: which physics setting the writing cell needs (timestep, solver and integrator).

    python experiments/physics_settings.py [--settings NAME ...] [--characters 一人あ永書]
        [--seeds 16] [--nan-seeds 128] [--max-steps N] [--physics-batch 1024] [--json out.json]

A setting is named `dt<ms>_it<iterations>_ls<line-search iterations>`, with `_euler` (the Euler
integrator instead of implicitfast) and `_noeulerdamp` (`mjDSBL_EULERDAMP`) as options, e.g.
`dt5_it5_ls8_euler`. It edits the compiled scene's `MjModel.opt`; the control step stays at
20 Hz, so substeps = 50 ms / timestep, and the ink is sampled 5 times per control step where the
substeps allow (`ink_every` = substeps / 5). The paper contact's solref timeconst is set to
the firmest MuJoCo's refsafe allows, max(4 ms, 2 x timestep) (refsafe would raise a smaller one
to 2 x timestep anyway). `dt2_it10_ls10` (4 ms contact) is the scene's setting (assets/xarm7/), the
reference the requirements are measured against, always run first
(docs/decisions.md#physics-step).

Per setting and character, the scripted expert replays its nominal plan open loop, pressing by
feel (`engine.expert_planner`), in one batched rollout of `--seeds` nominal episodes and
max(`--seeds`, `--nan-seeds`) perturbed ones (pose and lighting scale 1), ceil(1.25 x plan
steps) control steps (capped at `--max-steps`). Measured:

1. completion (`metrics.score_canvas`) of the nominal and of the first `--seeds` perturbed
   episodes; requirement: >= 95 % perturbed, pooled over the characters;
2. the pen's compression in its holder on the plan's pen-down steps (nominal): the median and
   its ratio to the baseline's; requirement: within 10 %;
3. the ink: the symmetric Chamfer distance, mm, between each nominal writing box and the
   baseline's of the same character and seed (mean of the two directed mean distances from an
   ink pixel, value < 128, to the nearest ink pixel of the other box); requirement: <= 0.2 mm
   on average (the max is reported beside it); the same for the perturbed episodes in the JSON;
4. NaN: episodes among the first `--nan-seeds` perturbed ones with a non-finite pose or qpos;
   requirement: none;
5. speed: compile (a 2-step rollout, less a second one), the rollouts' wall seconds and
   env-steps/s, and the physics alone (`substeps` mjx.step calls in a jitted, vmapped
   `lax.scan`, as experiments/bench_rollout.py's components; median of 5 after 2 warm-ups) at
   `--physics-batch` seeds from a pressing state.

Prints a markdown table (one row per setting) and the cheapest setting (physics ms) that meets
every requirement; `--json` writes everything. On a CPU keep it tiny, e.g. `--settings
dt2_it10_ls10 dt5_it5_ls8 --characters 一 --seeds 2 --nan-seeds 2 --max-steps 40
--physics-batch 16`. Timings compare only within one output (one process, one device).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import re
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from bench_rollout import _median_ms
from mujoco import mjx
from tqdm.auto import tqdm

import calligrax  # noqa: F401  (CPU XLA flag before jax starts)
from calligrax.eval.episodes import nan_to_none
from calligrax.task import glyphs, metrics
from calligrax.world import engine as world_engine
from calligrax.world import episodes, scene, servo

BASELINE = "dt2_it10_ls10"
DEFAULT_SETTINGS = (
    BASELINE,
    "dt2_it5_ls8",
    "dt2.5_it5_ls8",
    "dt5_it10_ls10",
    "dt5_it5_ls8",
    "dt5_it3_ls5",
    "dt10_it5_ls8",
)
CONTROL_S = 0.05  # 20 Hz
INK_SAMPLES = 5  # ink samples per control step (25 substeps, ink_every 5)
FIRMEST_TIMECONST = 0.004  # s: the paper contact's solref timeconst at a 2 ms step
EPISODE_FACTOR = 1.25
MIN_PERTURBED_COMPLETION = 0.95
COMPRESSION_TOL = 0.10
MAX_CHAMFER_MM = 0.2
INK_THRESHOLD = 128
_NAME = re.compile(r"dt(\d+(?:\.\d+)?)_it(\d+)_ls(\d+)((?:_euler|_noeulerdamp)*)")


@dataclasses.dataclass(frozen=True)
class Setting:
    """One physics setting of the cell.

    Attributes:
      name: e.g. "dt2.5_it5_ls8_euler".
      timestep: physics step, s.
      iterations: constraint solver iterations.
      ls_iterations: line-search iterations.
      euler: the Euler integrator (else implicitfast).
      eulerdamp: Euler's implicit joint damping (off: `mjDSBL_EULERDAMP`).
    """

    name: str
    timestep: float
    iterations: int
    ls_iterations: int
    euler: bool = False
    eulerdamp: bool = True

    @property
    def substeps(self) -> int:
        """Physics steps per 50-ms control step."""
        return round(CONTROL_S / self.timestep)

    @property
    def ink_every(self) -> int:
        """Substeps between ink samples: `INK_SAMPLES` per control step where they divide."""
        n = self.substeps
        divisors = [d for d in range(1, n + 1) if n % d == 0]
        return min(divisors, key=lambda d: (abs(n / d - INK_SAMPLES), d))


def parse_setting(name: str) -> Setting:
    """The `Setting` of a name like `dt5_it5_ls8[_euler][_noeulerdamp]` (ValueError if not)."""
    match = _NAME.fullmatch(name)
    if match is None:
        raise ValueError(
            f"setting {name!r}: expected dt<ms>_it<n>_ls<n>[_euler][_noeulerdamp], e.g. dt5_it5_ls8"
        )
    flags = match.group(4)
    setting = Setting(
        name=name,
        timestep=float(match.group(1)) / 1e3,
        iterations=int(match.group(2)),
        ls_iterations=int(match.group(3)),
        euler="_euler" in flags,
        eulerdamp="_noeulerdamp" not in flags,
    )
    if setting.substeps < 1 or abs(setting.substeps * setting.timestep - CONTROL_S) > 1e-9:
        raise ValueError(f"setting {name!r}: {1e3 * CONTROL_S:g} ms is no whole number of steps")
    return setting


def settings_arg(name: str) -> Setting:
    """argparse type: `parse_setting`, its error as argparse's."""
    try:
        return parse_setting(name)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def apply_setting(model: mujoco.MjModel, setting: Setting) -> mujoco.MjModel:
    """`model` with the setting's timestep, solver iterations, integrator and the firmest paper
    contact its timestep allows (edited in place)."""
    model.opt.timestep = setting.timestep
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, scene.PAPER_CONTACT_GEOM)
    model.geom_solref[geom, 0] = max(FIRMEST_TIMECONST, 2.0 * setting.timestep)
    model.opt.iterations = setting.iterations
    model.opt.ls_iterations = setting.ls_iterations
    if setting.euler:
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    if not setting.eulerdamp:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    return model


def contact_timeconst(model: mujoco.MjModel) -> tuple[float, float]:
    """(the paper contact's solref timeconst, the one the solver uses after refsafe), s."""
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, scene.PAPER_CONTACT_GEOM)
    timeconst = float(model.geom_solref[geom, 0])
    refsafe = not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_REFSAFE
    if refsafe and timeconst > 0:  # (negative solref: direct stiffness/damping, not raised)
        return timeconst, max(timeconst, 2.0 * model.opt.timestep)
    return timeconst, timeconst


def make_engine(setting: Setting) -> world_engine.Engine:
    """An engine of the scene under `setting`, without camera frames in its outputs."""
    model = apply_setting(scene.load_model(), setting)
    cfg = world_engine.RolloutConfig(
        substeps=setting.substeps, ink_every=setting.ink_every, record_images=False
    )
    return world_engine.Engine(model, cfg)


def chamfer_mm(box_a_NxN: np.ndarray, box_b_NxN: np.ndarray, box_size: float) -> float:
    """Symmetric Chamfer distance, mm, between the ink pixels of two writing boxes (0 when
    neither has ink, the box diagonal when one has none)."""
    ink_a, ink_b = box_a_NxN < INK_THRESHOLD, box_b_NxN < INK_THRESHOLD
    if not ink_a.any() and not ink_b.any():
        return 0.0
    px_mm = 1e3 * box_size / box_a_NxN.shape[0]
    if not ink_a.any() or not ink_b.any():
        return math.sqrt(2.0) * px_mm * box_a_NxN.shape[0]

    def to_ink(ink_NxN):
        # distanceTransform measures to the nearest zero pixel: zero on the ink.
        src = np.where(ink_NxN, 0, 255).astype(np.uint8)
        return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)

    a_to_b = float(to_ink(ink_b)[ink_a].mean())
    b_to_a = float(to_ink(ink_a)[ink_b].mean())
    return px_mm * 0.5 * (a_to_b + b_to_a)


def physics_ms(engine: world_engine.Engine, qpos_8: np.ndarray, batch: int) -> float:
    """ms of one control step's physics (`substeps` mjx.step in a `lax.scan`) vmapped over
    `batch` copies of the state `qpos_8` (arm joints + compression), the servo moving on."""
    m, cfg = engine.mjx_model, engine.cfg
    d = mjx.forward(m, mjx.make_data(m).replace(qpos=jnp.asarray(qpos_8, jnp.float32)))
    d_B = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *jnp.shape(x))), d)
    q_Bx7 = jnp.broadcast_to(jnp.asarray(qpos_8[:7], jnp.float32), (batch, 7))
    lag_7 = jnp.asarray(servo.lag_seconds(engine.model), jnp.float32)

    def physics(d, q_7):
        ctrl_Sx7 = servo.substep_ctrl(
            q_7, q_7 + 1e-3, lag_7, cfg.substeps, 1 / cfg.control_hz, xp=jnp
        )
        return jax.lax.scan(lambda d, c: (mjx.step(m, d.replace(ctrl=c)), None), d, ctrl_Sx7)[0]

    return _median_ms(jax.jit(jax.vmap(physics)), d_B, q_Bx7)


def pressing_state(result: world_engine.Rollout, down_T: np.ndarray) -> np.ndarray:
    """qpos_8 (arm joints + compression) of episode 0 at its middle pen-down step (the middle
    step when it has none)."""
    T = result.qpos_BxTx7.shape[1]
    (down,) = np.nonzero(down_T[:T])
    t = int(down[len(down) // 2]) if len(down) else T // 2
    return np.append(result.qpos_BxTx7[0, t], result.compression_BxT[0, t]).astype(np.float32)


def down_mask_T(plan, n_steps: int) -> np.ndarray:
    """Pen-down flags of the rollout's recorded steps: row k follows the planner's target for
    plan step k (held at the plan's last step)."""
    k_T = np.minimum(np.arange(n_steps), plan.num_steps - 1)
    return np.asarray(plan.pen_down_T, bool)[k_T]


def rate(flags) -> float:
    """Fraction of True (NaN for none)."""
    flags = list(flags)
    return sum(map(bool, flags)) / len(flags) if flags else math.nan


def stats(values) -> dict:
    """Mean, max and median of finite `values` (NaN for none)."""
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if not len(v):
        return {"mean": math.nan, "max": math.nan, "median": math.nan, "n": 0}
    return {"mean": v.mean(), "max": v.max(), "median": float(np.median(v)), "n": len(v)}


def run_character(
    engine: world_engine.Engine,
    glyph: glyphs.Glyph,
    plan,
    plan_length: int,
    args: argparse.Namespace,
    box: glyphs.WritingBox,
    timing: dict,
) -> dict:
    """One character's rollout under one engine: its writing boxes, scores and timings."""
    n_nom, n_pert = args.seeds, max(args.seeds, args.nan_seeds)
    nominal = engine.perturbations(np.arange(n_nom), 0.0, 0.0)
    perturbed = engine.perturbations(np.arange(n_pert), 1.0, 1.0)
    pert = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal, perturbed)
    batch = n_nom + n_pert
    # Padded to the longest plan: one state shape, so one compilation for every character.
    state = world_engine.expert_state([plan], batch, plan_length)
    n_steps = math.ceil(EPISODE_FACTOR * plan.num_steps)
    n_steps = n_steps if args.max_steps is None else min(n_steps, args.max_steps)
    if "compile_s" not in timing:
        first = engine.rollout(world_engine.expert_planner, state, pert, 2).seconds
        again = engine.rollout(world_engine.expert_planner, state, pert, 2).seconds
        timing.update(compile_s=first - again, warm_two_step_s=again)
    result = engine.rollout(world_engine.expert_planner, state, pert, n_steps)
    timing["rollout_s"] += result.seconds
    timing["env_steps"] += batch * (n_steps - 1)

    _, paper_xy_Bx2, _ = engine.paper_places(pert)
    boxes_BxNxN = np.stack(
        [
            episodes.writing_box(result.canvas_BxHxW[b], box, paper_xy_Bx2[b], engine.cfg.ink)
            for b in range(n_nom + args.seeds)
        ]
    )
    glyph_ref = metrics.glyph_reference(glyph, boxes_BxNxN.shape[-1], box.size)
    completion_B = [
        metrics.score_canvas(image, glyph, box.size, reference=glyph_ref)["completion"]
        for image in boxes_BxNxN
    ]
    down_T = down_mask_T(plan, n_steps)
    finite_B = np.isfinite(result.pose_BxTx7).all(axis=(1, 2))
    finite_B &= np.isfinite(result.qpos_BxTx7).all(axis=(1, 2))
    return {
        "episode_steps": n_steps,
        "boxes_nominal": boxes_BxNxN[:n_nom],
        "boxes_perturbed": boxes_BxNxN[n_nom:],
        "completion_nominal": completion_B[:n_nom],
        "completion_perturbed": completion_B[n_nom:],
        "compression_m": result.compression_BxT[:n_nom][:, down_T].ravel(),
        "nan_episodes": int((~finite_B[n_nom : n_nom + args.nan_seeds]).sum()),
        "pressing_qpos_8": pressing_state(result, down_T),
    }


def run_setting(
    setting: Setting,
    chars: list[str],
    plans: dict,
    args: argparse.Namespace,
    baseline: dict | None,
    bar,
) -> dict:
    """Every measurement of one setting (`baseline`: the baseline's row, None for itself)."""
    engine = make_engine(setting)
    timeconst, effective = contact_timeconst(engine.model)
    bar.write(
        f"{setting.name}: {setting.substeps} substeps of {1e3 * setting.timestep:g} ms, "
        f"ink every {setting.ink_every}; paper contact timeconst {1e3 * timeconst:g} ms -> "
        f"effective {1e3 * effective:g} ms"
    )
    box = glyphs.WritingBox()
    plan_length = max(p.num_steps for p in plans.values())
    timing = {"rollout_s": 0.0, "env_steps": 0}
    per_char, boxes = {}, {}
    for char in chars:
        bar.set_postfix_str(f"{setting.name} {char}")
        out = run_character(
            engine, glyphs.load_glyph(char), plans[char], plan_length, args, box, timing
        )
        boxes[char] = {"nominal": out["boxes_nominal"], "perturbed": out["boxes_perturbed"]}
        entry = {
            "episode_steps": out["episode_steps"],
            "completion_nominal": rate(out["completion_nominal"]),
            "completion_perturbed": rate(out["completion_perturbed"]),
            "compression_median_mm": 1e3 * float(np.median(out["compression_m"]))
            if out["compression_m"].size
            else math.nan,
            "nan_episodes": out["nan_episodes"],
            "_completion": (out["completion_nominal"], out["completion_perturbed"]),
            "_compression_m": out["compression_m"],
        }
        for cond in ("nominal", "perturbed"):
            if baseline is None:
                dist = [0.0] * len(boxes[char][cond])
            else:
                ref = baseline["_boxes"][char][cond]
                dist = [chamfer_mm(a, b, box.size) for a, b in zip(boxes[char][cond], ref)]
            entry[f"chamfer_{cond}_mm"] = stats(dist)
            entry[f"_chamfer_{cond}"] = dist
        if char == chars[0]:
            timing["pressing_qpos_8"] = out["pressing_qpos_8"]
        per_char[char] = entry
        bar.update()
    bar.set_postfix_str(f"{setting.name} physics @{args.physics_batch}")
    phys = physics_ms(engine, timing.pop("pressing_qpos_8"), args.physics_batch)
    return summarize(setting, timeconst, effective, per_char, boxes, timing, phys, baseline)


def summarize(setting, timeconst, effective, per_char, boxes, timing, phys, baseline) -> dict:
    """A setting's row: pooled measurements, requirements met, per-character entries."""
    pooled_nom = [c for e in per_char.values() for c in e["_completion"][0]]
    pooled_pert = [c for e in per_char.values() for c in e["_completion"][1]]
    comp_m = np.concatenate([e.pop("_compression_m") for e in per_char.values()])
    for e in per_char.values():
        e.pop("_completion")
    median_mm = 1e3 * float(np.median(comp_m)) if comp_m.size else math.nan
    reference_mm = baseline["compression_median_mm"] if baseline else median_mm
    ratio = median_mm / reference_mm if reference_mm > 0 else math.nan
    chamfer = {
        cond: stats([x for e in per_char.values() for x in e.pop(f"_chamfer_{cond}")])
        for cond in ("nominal", "perturbed")
    }
    nan_episodes = sum(e["nan_episodes"] for e in per_char.values())
    checks = {
        "perturbed_completion": rate(pooled_pert) >= MIN_PERTURBED_COMPLETION,
        "compression": abs(ratio - 1.0) <= COMPRESSION_TOL,
        "chamfer": chamfer["nominal"]["mean"] <= MAX_CHAMFER_MM,
        "no_nan": nan_episodes == 0,
    }
    row = {
        "setting": setting.name,
        "timestep_ms": 1e3 * setting.timestep,
        "iterations": setting.iterations,
        "ls_iterations": setting.ls_iterations,
        "integrator": "euler" if setting.euler else "implicitfast",
        "eulerdamp": setting.eulerdamp,
        "substeps": setting.substeps,
        "ink_every": setting.ink_every,
        "contact_timeconst_ms": 1e3 * timeconst,
        "effective_timeconst_ms": 1e3 * effective,
        "physics_ms_per_control_step": phys,
        "completion_nominal": rate(pooled_nom),
        "completion_perturbed": rate(pooled_pert),
        "compression_median_mm": median_mm,
        "compression_ratio": ratio,
        "chamfer_nominal_mm": chamfer["nominal"],
        "chamfer_perturbed_mm": chamfer["perturbed"],
        "nan_episodes": nan_episodes,
        "compile_s": timing["compile_s"],
        "warm_two_step_s": timing["warm_two_step_s"],
        "rollout_s": timing["rollout_s"],
        "env_steps": timing["env_steps"],
        "env_steps_per_s": timing["env_steps"] / timing["rollout_s"],
        "checks": checks,
        "passes": all(checks.values()),
        "per_character": per_char,
        "_boxes": boxes,
    }
    return row


def table(rows: list[dict], physics_batch: int) -> list[str]:
    """The markdown table, one row per setting."""
    lines = [
        f"| setting | substeps | contact timeconst ms | physics ms @{physics_batch} | nominal | "
        "perturbed | compression mm (ratio) | chamfer mm mean / max | NaN episodes | "
        "rollout s | meets all |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | :---: |",
    ]
    for r in rows:
        ch = r["chamfer_nominal_mm"]
        lines.append(
            f"| {r['setting']} | {r['substeps']} | {r['effective_timeconst_ms']:g} | "
            f"{r['physics_ms_per_control_step']:.2f} | {r['completion_nominal']:.3f} | "
            f"{r['completion_perturbed']:.3f} | {r['compression_median_mm']:.3f} "
            f"({r['compression_ratio']:.3f}) | {ch['mean']:.3f} / {ch['max']:.3f} | "
            f"{r['nan_episodes']} | {r['rollout_s']:.1f} | {'yes' if r['passes'] else 'no'} |"
        )
    return lines


def cheapest_passing(rows: list[dict]) -> str | None:
    """The name of the setting of least physics ms that meets every requirement (None if none)."""
    passing = [r for r in rows if r["passes"]]
    return (
        min(passing, key=lambda r: r["physics_ms_per_control_step"])["setting"] if passing else None
    )


def write_json(path: str, rows: list[dict], chars: list[str], args, total_s: float) -> None:
    """Every measured setting's row (less the writing boxes) and the run's context, to `path`."""
    device = jax.devices()[0]
    result = nan_to_none(
        {
            "platform": device.platform,
            "device_kind": str(device.device_kind),
            "devices": len(jax.local_devices()),
            "host": platform.platform(),
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "characters": "".join(chars),
            "seeds": args.seeds,
            "nan_seeds": args.nan_seeds,
            "max_steps": args.max_steps,
            "physics_batch": args.physics_batch,
            "requirements": {
                "min_perturbed_completion": MIN_PERTURBED_COMPLETION,
                "compression_ratio_tol": COMPRESSION_TOL,
                "max_chamfer_mean_mm": MAX_CHAMFER_MM,
                "nan_episodes": 0,
            },
            "baseline": BASELINE,
            "cheapest_passing": cheapest_passing(rows),
            "total_s": total_s,
            "table": table(rows, args.physics_batch),
            "settings": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
        }
    )
    tmp = f"{path}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(result, f, ensure_ascii=False, indent=1)
    os.replace(tmp, path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", type=settings_arg, default=None,
                        help=f"default: {' '.join(DEFAULT_SETTINGS)}; {BASELINE} always runs first")  # fmt: skip
    parser.add_argument("--characters", default="一人あ永書")
    parser.add_argument("--seeds", type=int, default=16, help="nominal and perturbed seeds")
    parser.add_argument("--nan-seeds", type=int, default=128, help="perturbed seeds for NaNs")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on the episode steps")
    parser.add_argument("--physics-batch", type=int, default=1024)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.seeds < 1 or args.nan_seeds < 0 or (args.max_steps is not None and args.max_steps < 2):
        parser.error("--seeds must be >= 1, --nan-seeds >= 0, --max-steps >= 2")

    t_start = time.perf_counter()
    chosen = args.settings or [parse_setting(n) for n in DEFAULT_SETTINGS]
    names = list(dict.fromkeys([BASELINE, *(s.name for s in chosen)]))
    settings = [parse_setting(n) for n in names]
    chars = list(dict.fromkeys(args.characters))
    model = scene.load_model()
    box = glyphs.WritingBox()
    plans = {c: episodes.reference_plan(model, glyphs.load_glyph(c), box) for c in chars}

    rows: list[dict] = []
    bar = tqdm(total=len(settings) * len(chars), desc="settings x characters", unit="char")
    for setting in settings:
        rows.append(run_setting(setting, chars, plans, args, rows[0] if rows else None, bar))
        bar.write("\n".join(table(rows[-1:], args.physics_batch)[2:]))
        if args.json:  # after every setting: a cut-off run keeps what it measured
            write_json(args.json, rows, chars, args, time.perf_counter() - t_start)
    bar.close()

    lines = table(rows, args.physics_batch)
    cheapest = cheapest_passing(rows)
    device = jax.devices()[0]
    print(f"\n{device.platform} ({device.device_kind}), {len(chars)} character(s) {''.join(chars)}, "
          f"{args.seeds} seeds, {args.nan_seeds} NaN seeds\n")  # fmt: skip
    print("\n".join(lines))
    print(f"\ncheapest setting meeting every requirement: {cheapest or 'none'}")
    total_s = time.perf_counter() - t_start
    print(f"total {total_s:.1f} s")
    if args.json:
        write_json(args.json, rows, chars, args, total_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
