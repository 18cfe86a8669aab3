"""One training run and its evaluation, many of them at once, and their statistics: what the
studies over training seeds share (train_seeds.py, recipes.py, ablations/run.py, rules.py).

    python experiments/study.py RUN --config NAME [--config NAME ...] --seed S [--seeds 64]
                                [field=value ...]

trains the named configs (in order, then the overrides, then `seed=S`) into RUN unless a
checkpoint there has reached the config's steps, resumes a run that has not, and evaluates the
policy the run chose (`eval --seeds N --no-video`, both conditions) into `RUN/eval/` unless a
complete evaluation of that policy on those seeds is there. `RUN/where.json` records where
each part ran (host, device, wall time). `run_jobs` runs many such processes at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import io
from calligrax.errors import CalligraxError, ConfigError
from calligrax.eval import run as eval_run
from calligrax.eval.config import EvalConfig
from calligrax.task import metrics
from calligrax.train import checkpoint, rounds
from calligrax.train.config import TrainConfig, config_to_dict, resolve_config

WHERE = "where.json"
"""A run folder's record of where its training and evaluation ran."""
BOOTSTRAP = 4000
"""Draws of `paired_difference`'s bootstrap."""


@dataclasses.dataclass(frozen=True)
class Job:
    """One training run and the evaluation of its chosen policy.

    Attributes:
      configs: the named configs, applied in order (`resolve_config`).
      overrides: `field=value` overrides after them (a run name among them, say).
      seed: the training seed (`seed=S`, the root of every PRNG key of the run).
      run_dir: the run folder; the evaluation goes to `<run_dir>/eval/`.
    """

    configs: tuple[str, ...]
    overrides: tuple[str, ...]
    seed: int
    run_dir: Path

    def config(self) -> TrainConfig:
        """The job's training config."""
        return resolve_config(self.configs, [*self.overrides, f"seed={self.seed}"])

    def command(self, eval_seeds: int) -> list[str]:
        """This module's command line that runs the job."""
        names = [arg for c in self.configs for arg in ("--config", c)]
        return [sys.executable, str(Path(__file__).resolve()), str(self.run_dir), *names,
                "--seed", str(self.seed), "--seeds", str(eval_seeds), *self.overrides]  # fmt: skip


def train_and_eval(job: Job, eval_seeds: int) -> dict:
    """Trains `job` unless done, then evaluates its chosen policy on seeds 0..eval_seeds-1
    unless done; the evaluation's report.json. Each part that ran is added to `where.json`.

    Raises:
      ConfigError: the run folder holds a run of another config; what training and evaluation
        raise.
    """
    report = finished(job, eval_seeds)
    if report is not None:
        return report
    run_dir, progress = Path(job.run_dir), sys.stderr.isatty()
    cfg = job.config()
    t0 = time.perf_counter()
    print(f"[{run_dir}] {cfg.steps} training steps", file=sys.stderr, flush=True)
    if rounds.train_or_resume(cfg, run_dir, progress):
        _record(run_dir, "train", time.perf_counter() - t0)
    eval_dir = run_dir / "eval"
    shutil.rmtree(eval_dir, ignore_errors=True)  # an incomplete evaluation, or another's
    print(f"[{run_dir}] evaluating {eval_seeds} seeds", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    cfg_eval = EvalConfig(seeds=eval_seeds, video=False)
    result = eval_run.evaluate_checkpoint(run_dir, cfg_eval, None, eval_dir, progress=progress)
    _record(run_dir, "eval", time.perf_counter() - t0)
    return result.report


def finished(job: Job, eval_seeds: int) -> dict | None:
    """`job`'s report.json where its run folder holds an evaluation on these seeds of the
    policy the run chooses now (`train_and_eval` evaluates only a trained run); else None.
    A run folder without checkpoints (a job run on another machine, its config, `where.json`
    and evaluation brought back) keeps its evaluation.

    Raises:
      ConfigError: the run folder holds a run of another config.
    """
    run_dir = Path(job.run_dir)
    check_config(job.config(), run_dir)
    path = run_dir / "eval" / "report.json"
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    if report["seeds"] != list(range(eval_seeds)):
        return None
    if not checkpoint.list_checkpoints(run_dir):
        return report if (run_dir / WHERE).is_file() else None
    try:
        policy = checkpoint.resolve_policy(run_dir).name  # a DAgger run's chosen one
    except CalligraxError:
        return None
    return report if Path(report["source"]["path"]).name == policy else None


def check_config(cfg: TrainConfig, run_dir: Path) -> None:
    """Refuses a run folder whose config.json is another config than `cfg`: a study resumes
    and skips its own runs only."""
    saved = Path(run_dir) / "config.json"
    if not saved.is_file():
        return
    try:
        theirs = _flat(config_to_dict(resolve_config([str(saved)])))
    except ConfigError as err:
        raise ConfigError(f"{saved} does not load ({err}): move {run_dir} away") from None
    ours = _flat(config_to_dict(cfg))
    diff = [k for k in sorted(ours.keys() | theirs.keys())
            if json.dumps(ours.get(k)) != json.dumps(theirs.get(k))]  # fmt: skip
    if diff:
        shown = "; ".join(f"{k} {theirs.get(k)!r}, not {ours.get(k)!r}" for k in diff[:3])
        raise ConfigError(
            f"{run_dir} holds a run of another config (its {shown}{'; ...' if len(diff) > 3 else ''})"
            ": pass another --runs folder, or move it away"
        )


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def where(run_dir: Path) -> dict:
    """`<run_dir>/where.json`: {"train": [one entry per invocation that trained], "eval":
    entry}, each entry {"host", "device", "devices", "wall_s", "finished"}; {} if none."""
    path = Path(run_dir) / WHERE
    return json.loads(path.read_text()) if path.is_file() else {}


def _record(run_dir: Path, part: str, wall_s: float) -> None:
    entry = {
        "host": socket.gethostname(),
        "device": str(jax.devices()[0].device_kind),
        "devices": jax.device_count(),
        "wall_s": round(wall_s, 1),
        "finished": io.timestamp(),
    }
    record = where(run_dir)
    if part == "train":  # a resumed run's invocations add up
        record["train"] = [*record.get("train", []), entry]
    else:
        record[part] = entry
    io.write_json(Path(run_dir) / WHERE, record)


def run_jobs(jobs: Sequence[Job], eval_seeds: int, parallel: int, root: Path) -> dict[Job, dict]:
    """Runs every job not `finished` yet as a process of its own (`Job.command`), `parallel` at
    once, each writing `<root>/logs/<its run folder under root>.log`; every job's report.

    Raises:
      SystemExit: a job failed (naming its log).
    """
    todo = []
    for job in jobs:
        if finished(job, eval_seeds) is None:
            todo.append(job)
        else:
            print(f"[{job.run_dir}] trained and evaluated already", file=sys.stderr)
    logs = [root / "logs" / (str(Path(j.run_dir).relative_to(root)).replace(os.sep, "_") + ".log")
            for j in todo]  # fmt: skip
    failed = run_processes([(j.command(eval_seeds), log) for j, log in zip(todo, logs)], parallel)
    if failed:
        raise SystemExit(
            f"error: {len(failed)} of {len(todo)} jobs failed; see {', '.join(map(str, failed))}"
        )
    reports = {job: finished(job, eval_seeds) for job in jobs}
    missing = [str(j.run_dir) for j, r in reports.items() if r is None]
    if missing:
        raise SystemExit(f"error: no complete evaluation in {', '.join(missing)} after its job")
    return reports


def run_processes(tasks: Sequence[tuple[list[str], Path]], parallel: int) -> list[Path]:
    """Runs each (command, log file) as a process appending to its log, `parallel` at once;
    the logs of those that failed."""
    env = dict(os.environ)
    if parallel > 1:  # several JAX processes share one GPU only without preallocation
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

    def one(task: tuple[list[str], Path]) -> Path | None:
        cmd, log = task
        log.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with log.open("a") as f:
            f.write(f"# {io.timestamp()}: {' '.join(cmd)}\n")
            f.flush()
            done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, check=False)
        status = "failed" if done.returncode else "done"
        minutes = (time.perf_counter() - t0) / 60
        print(f"{status} in {minutes:.1f} min: {log}", file=sys.stderr, flush=True)
        return log if done.returncode else None

    with ThreadPoolExecutor(max(1, parallel)) as pool:
        return [log for log in pool.map(one, tasks) if log is not None]


def outcomes(report: dict, cond: str, chars: str | None = None) -> np.ndarray:
    """Completion (0/1) of every episode of `chars` (default the report's) under `cond`,
    character by character in seed order."""
    chars = report["characters"] if chars is None else chars
    return np.asarray(
        [
            bool(e["completion"])
            for c in chars
            for e in report["per_character"][c][cond]["episodes"]
        ],
        float,
    )


def pooled(reports: Iterable[dict], cond: str, chars: str | None = None) -> dict:
    """Completed episodes of `chars` (default each report's) under `cond` in each report (one
    per training seed) and the 95 % Wilson interval of them pooled:
    {"per_seed", "n_per_seed", "ci95"}."""
    each = [outcomes(r, cond, chars) for r in reports]
    ks, ns = [int(e.sum()) for e in each], [len(e) for e in each]
    return {"per_seed": ks, "n_per_seed": ns,
            "ci95": list(metrics.wilson_interval(sum(ks), sum(ns)))}  # fmt: skip


def paired_difference(
    base: Sequence[np.ndarray], other: Sequence[np.ndarray], seed: int = 0
) -> tuple[float, float, float]:
    """Pooled rate of `other` minus `base` and its 95 % bootstrap interval: (Δ, lo, hi).

    `base[i]` and `other[i]` are the outcomes of one training seed (or run), episode j of both
    the same character, evaluation seed and condition. Each of `BOOTSTRAP` draws resamples the
    seeds with replacement, then the episodes within each drawn seed; with one seed, the
    episodes only.

    Raises:
      ConfigError: a pair of different lengths, or no pairs.
    """
    diff = []
    for i, (b, o) in enumerate(zip(base, other, strict=True)):
        if len(b) != len(o) or not len(b):
            raise ConfigError(
                f"paired_difference: pair {i} has {len(b)} and {len(o)} episodes: pair "
                "evaluations of the same characters and seeds"
            )
        diff.append(np.asarray(o, float) - np.asarray(b, float))
    if not diff:
        raise ConfigError("paired_difference: no pairs of outcomes")
    rng = np.random.default_rng(seed)
    n_S = np.array([len(d) for d in diff])
    point = sum(d.sum() for d in diff) / n_S.sum()
    pick_BxS = rng.integers(0, len(diff), (BOOTSTRAP, len(diff)))
    total_B, count_B, draw_B = np.zeros(BOOTSTRAP), np.zeros(BOOTSTRAP), np.arange(BOOTSTRAP)
    for slot in range(len(diff)):  # each slot's seed, its episodes resampled afresh
        sums_SxB = np.stack([d[rng.integers(0, len(d), (BOOTSTRAP, len(d)))].sum(1) for d in diff])
        total_B += sums_SxB[pick_BxS[:, slot], draw_B]
        count_B += n_S[pick_BxS[:, slot]]
    lo, hi = np.percentile(total_B / count_B, [2.5, 97.5])
    return float(point), float(lo), float(hi)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="the run folder")
    parser.add_argument("--config", action="append", required=True, help="a named config")
    parser.add_argument("--seed", type=int, required=True, help="the training seed")
    parser.add_argument("--seeds", type=int, default=64, help="evaluation seeds per character")
    parser.add_argument("overrides", nargs="*", help="config overrides, field=value")
    args = parser.parse_intermixed_args()  # RUN, then options, then the overrides
    try:
        train_and_eval(Job(tuple(args.config), tuple(args.overrides), args.seed, args.run),
                       args.seeds)  # fmt: skip
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
