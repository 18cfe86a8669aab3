"""Training with DAgger's rounds: the plain run, then each round's rollouts and updates, then
the run's choice of policy (docs/decisions.md#dagger).

`train_all` is what `calligrax train` runs: without `dagger.rounds` it is the plain loop
(`calligrax.train.run.run`); with rounds it runs that loop up to the first round's step, then
per round the newest checkpoint's labelled rollouts (`calligrax.train.dagger.rollout_round`,
unless the round's recordings are complete) and `dagger.steps_per_round` more updates on the
demonstrations plus every round's recordings so far, resuming the run folder; at the last
step the final policy's rollouts and the choice (`dagger.choose`, `<run>/best.json`).
`train_or_resume` does the same for studies that resume a folder or skip a finished one.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from calligrax.errors import CalligraxError, ConfigError
from calligrax.train import checkpoint, dagger
from calligrax.train.config import TrainConfig
from calligrax.train.dataset import build_dataset, read_demos
from calligrax.train.run import REPORT, RunResult, run
from calligrax.train.step import TrainState


def train_or_resume(cfg: TrainConfig, run_dir: str | Path, progress: bool = True) -> bool:
    """Trains `cfg` into `run_dir` unless a checkpoint there has reached `cfg.steps`; resumes a
    folder with an earlier checkpoint (for studies that resume). Returns whether it trained."""
    run_dir = Path(run_dir)
    try:
        chosen = not cfg.dagger.rounds or (run_dir / checkpoint.BEST_FILE).is_file()
        done = chosen and (run_dir / REPORT).is_file()
        if checkpoint.load_checkpoint(run_dir).step >= cfg.steps and done:
            return False
        resume = run_dir
    except CalligraxError:
        resume = None
    if resume is not None:
        train_all(cfg, resume=resume, progress=progress)
    else:
        train_all(cfg, run_dir, overwrite=run_dir.exists(), progress=progress)
    return True


def train_all(
    cfg: TrainConfig,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    overwrite: bool = False,
    stop_at: int | None = None,
    progress: bool = True,
    engine=None,
) -> RunResult:
    """`run` (`calligrax.train.run`) up to the DAgger rounds, then each round of `cfg.dagger`
    (`calligrax.train.dagger`): its rollouts unless complete, then its updates on the grown
    dataset, resuming the run; at the last step, the final policy's rollouts and the run's
    choice of policy (`_choose`). Arguments as `run`'s, and the rollouts' engine (default
    `dagger.make_engine()`); without rounds it is `run`."""
    rounds = cfg.dagger.rounds
    if not rounds:
        return run(cfg, run_dir, resume, overwrite, stop_at, progress)
    if jax.process_count() > 1:
        raise ConfigError(
            f"dagger.rounds={rounds}: a round's rollouts run in one process, not "
            f"{jax.process_count()}; train across hosts with dagger.rounds=0"
        )
    starts = dagger.round_starts(cfg)  # the steps each round starts from, then the last one
    base = starts[0]
    limit = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    result = None
    if resume is None or checkpoint.load_checkpoint(resume).step < base:
        result = run(cfg, run_dir, resume, overwrite, min(base, limit), progress)
        run_dir = result.run_dir
    else:
        run_dir = checkpoint.resolve(resume).parent
    demos = None
    for r, end in enumerate(starts[1:], start=1):
        if limit <= starts[r - 1]:
            break
        ckpt = checkpoint.load_checkpoint(run_dir)
        if ckpt.step >= end and (end < cfg.steps or (run_dir / REPORT).is_file()):
            continue
        folder = dagger.round_dir(run_dir, r)
        if not (folder / dagger.COMPLETE).is_file():
            engine = engine or dagger.make_engine()
            dagger.rollout_round(engine, ckpt, cfg, r, folder, progress)
        demos = demos or read_demos(cfg, progress)  # read once for every round
        extra = [
            rec for k in range(1, r + 1)
            for rec in dagger.round_recordings(run_dir, k, cfg.data.characters)
        ]  # fmt: skip
        dataset = build_dataset([*demos, *extra], cfg, ckpt.norm)
        result = run(cfg, resume=run_dir, stop_at=min(end, limit), progress=progress,
                               dataset=dataset)  # fmt: skip
    if limit >= cfg.steps and (
        result is not None or not (run_dir / checkpoint.BEST_FILE).is_file()
    ):
        result = _choose(cfg, run_dir, result, engine, progress)
    if result is None:  # every round was done already
        raise ConfigError(f"{run_dir} is at step {cfg.steps} = steps: nothing left to train")
    return result


def _choose(cfg, run_dir: Path, result: RunResult | None, engine, progress: bool) -> RunResult:
    """Rolls out the final policy (round `rounds + 1`) unless done and chooses the run's policy
    (`dagger.choose`); the run's result, read back from its checkpoint if nothing trained."""
    ckpt = checkpoint.load_checkpoint(run_dir)
    if ckpt.step != cfg.steps:
        raise ConfigError(f"{ckpt.path} is past steps={cfg.steps}: the rounds do not end there")
    folder = dagger.round_dir(run_dir, cfg.dagger.rounds + 1)
    if not (folder / dagger.COMPLETE).is_file():
        engine = engine or dagger.make_engine()
        dagger.rollout_round(engine, ckpt, cfg, cfg.dagger.rounds + 1, folder, progress)
    best = dagger.choose(run_dir, cfg)
    if progress:
        scores = ", ".join(f"step {k}: {v}" for k, v in best["completed"].items())
        lo, hi = best["wilson95"]
        print(
            f"dagger: the run's policy is {best['checkpoint']}, completion "
            f"{best['completion']:.2f} [{lo:.2f}, {hi:.2f}] (rollouts completed {scores})"
        )
    if result is not None:
        return result
    report = run_dir / REPORT
    state = TrainState(ckpt.params, ckpt.opt_state, jnp.asarray(ckpt.step, jnp.int32))
    return RunResult(
        run_dir, state, ckpt.step, json.loads(report.read_text()) if report.is_file() else None,
        0.0, 0,
    )  # fmt: skip
