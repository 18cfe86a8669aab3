"""The plain training loop: one jitted step, checkpoints, exact resume, the run folder.

`run` trains (or continues) one config into its run folder; DAgger's rounds around it are
`calligrax.train.rounds`, the command line `calligrax.train.__main__`.

Data: every frame of the demonstrations stays on the device as uint8, with its normalized pose
and time. A training sample is (demonstration, step t) for t in [0, T-2]: the window of frames
max(start, t-W+1) .. t (the start padded by repeating frame 0, as `calligrax.policy.model` says), and
the targets of frame t+1. Demonstrations are split by index: per character, the first
`val_per_character` are validation, the rest training.

One `jax.jit` (state donated) covers sampling the batch, gathering it on the device,
augmentation, the loss and its gradient, and the optax update: `train_step(state, key)`. The
per-step key is `fold_in(key, step)`, so a run resumed from a checkpoint (params, optimizer
state, step, key) continues bit for bit. Metrics are fetched one step late so the host never
waits for the device; a non-finite loss term or gradient raises `TrainingDivergedError` before
anything of that state is saved.

A run folder `runs/<name>-<YYYYmmdd-HHMMSS>/` (or `run_dir`) gets config.json at the start,
metrics.jsonl, loss_curves.png, ckpt_<step>/ (see `calligrax.train.checkpoint`), and at the end
report.json + REPORT.md: the offline (teacher-forced) errors per character on the validation
demonstrations and, for comparison, on as many training demonstrations.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import calligrax
from calligrax import devices, io
from calligrax.errors import ConfigError
from calligrax.train import checkpoint, dagger, optim
from calligrax.train.config import TrainConfig, config_to_dict
from calligrax.train.dataset import Dataset, load_dataset
from calligrax.train.offline import Evaluator, offline_report, report_markdown
from calligrax.train.step import LOSS_TERMS, TrainState, TrainStep, check_finite, init_state
from calligrax.viz import plots

# --------------------------------------------------------------------------------------------
# The run.


def _default_run_dir(cfg: TrainConfig) -> Path:
    return io.RUNS_DIR / f"{cfg.name}-{io.timestamp()}"


def _hint(run_dir: Path) -> str:
    return f"pass --overwrite to replace it, or --resume {run_dir} to continue it"


REPORT = "report.json"
"""The run's offline report, written once its last step is done."""


def _metrics_error(path: Path, n: int, what: str) -> ConfigError:
    return ConfigError(
        f"{path} line {n} {what}: the run folder is damaged; restore the file, or continue in "
        "a new folder with --resume <its ckpt_*> --out NEW"
    )


def read_metrics(path: Path, max_step: int | None = None) -> list[dict]:
    """The records of a run's metrics.jsonl up to `max_step`; a torn last line (a run killed
    while writing it) is dropped with a note, any other bad line refused by name and line:
    not UTF-8, not JSON, or without an integer `step` >= 0 and a `split` of train or val."""
    if not path.is_file():
        return []
    try:
        lines = path.read_bytes().splitlines()
    except OSError as err:
        raise ConfigError(f"{path} cannot be read: {err.strerror or err}") from None
    records = []
    for n, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw.decode("utf-8"))
            valid = isinstance(record, dict) and "step" in record
        except UnicodeDecodeError:
            raise _metrics_error(path, n, "is not UTF-8 text") from None
        except ValueError:
            valid = False
        if not valid:
            if n == len(lines):
                print(f"{path}: dropping its torn last line {n}", file=sys.stderr)
                continue
            raise _metrics_error(path, n, "is not a metrics record") from None
        step = record["step"]
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise _metrics_error(path, n, f"has step {step!r}: expected an integer >= 0")
        if record.get("split") not in ("train", "val"):
            raise _metrics_error(
                path, n, f"has split {record.get('split')!r}: expected train or val"
            )
        if max_step is None or step <= max_step:
            records.append(record)
    return records


def _check_records(records: list[dict], path: Path, ckpt: checkpoint.Checkpoint) -> None:
    """Refuses metrics.jsonl when it lacks records the checkpoint says were written before it
    (an emptied or cut file), or holds more (records from elsewhere)."""
    expected = ckpt.log_window.get("records")
    if expected is not None and len(records) != expected:
        raise ConfigError(
            f"{path} holds {len(records)} records up to step {ckpt.step}, but {expected} were "
            f"written before {ckpt.path.name}: the file was emptied, cut or mixed; restore it, "
            f"or continue in a new folder with --resume {ckpt.path} --out NEW"
        )


def _report_step(run_dir: Path) -> int | None:
    """The step of a run folder's report.json (None: none, or unreadable)."""
    try:
        step = json.loads((run_dir / REPORT).read_text()).get("step")
    except (OSError, ValueError, AttributeError):
        return None
    return step if isinstance(step, int) and not isinstance(step, bool) else None


def _check_newest(ckpt: checkpoint.Checkpoint, run_dir: Path) -> None:
    """Refuses to continue a run folder from a checkpoint older than what the folder holds:
    its metrics and report past that step would be cut, newer checkpoints left behind."""
    newer = [p.name for p in checkpoint.list_checkpoints(run_dir)
             if checkpoint.step_of(p) > ckpt.step]  # fmt: skip
    report = _report_step(run_dir)
    if report is not None and report > ckpt.step:
        newer.append(f"{REPORT} (step {report})")
    if newer:
        raise ConfigError(
            f"{run_dir} holds {', '.join(newer)}, newer than {ckpt.path.name}: continuing from "
            f"it would cut them; pass --resume {run_dir} for the newest, or --resume "
            f"{ckpt.path} --out NEW to continue from it in a new folder"
        )


@dataclass(frozen=True)
class RunResult:
    """What `run` returns.

    Attributes:
      run_dir: the run folder.
      state: the final train state (host arrays are not fetched).
      step: updates done.
      report: the offline report (None when stopped early by `stop_at`).
      steps_per_s: measured over the steps after the first (compile) one.
      trace_count: traces of the train step during this run (1 when it compiled once, 0 when
        this process had already compiled it for the same config).
    """

    run_dir: Path
    state: TrainState
    step: int
    report: dict | None
    steps_per_s: float
    trace_count: int


def run(
    cfg: TrainConfig,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    overwrite: bool = False,
    stop_at: int | None = None,
    progress: bool = True,
    dataset: Dataset | None = None,
) -> RunResult:
    """Trains (or continues training) a policy and writes its run folder.

    Args:
      cfg: the config (for a resume, the checkpoint's config with any overrides).
      run_dir: the folder; default `runs/<name>-<timestamp>` (a resume: the resumed folder).
      resume: a run folder or checkpoint to continue from (its model must equal cfg.model).
      overwrite: replace an existing calligrax run folder `run_dir` instead of refusing it
        (after every input was checked; never a folder that is not a run's). The old run is
        moved aside and deleted only once the new one has written its first checkpoint;
        a failure or an interrupt before that puts it back as it was.
      stop_at: stop (with a checkpoint, without the report) after this many updates, as an
        interrupted run would; `cfg.steps` still sets the schedule.
      progress: show progress bars.
      dataset: prebuilt device data (tests); loaded from `cfg.data` when None.

    Raises:
      ConfigError, CheckpointError, RecordingError, TrainingDivergedError.
    """
    t_start = time.perf_counter()
    ckpt = None
    if resume is not None:
        ckpt = checkpoint.load_checkpoint(resume, expect_config=cfg)
        run_dir = Path(run_dir) if run_dir is not None else ckpt.path.parent
        fresh = run_dir.resolve() != ckpt.path.parent.resolve()
        # A run whose steps are done but whose report is missing (stopped between its last
        # checkpoint and its report) resumes to write the report.
        unreported = not fresh and ckpt.step == cfg.steps and not (run_dir / REPORT).is_file()
        if ckpt.step >= cfg.steps and not unreported:
            raise ConfigError(
                f"{ckpt.path} is at step {ckpt.step} >= steps={cfg.steps}: pass --steps N with "
                f"N > {ckpt.step} to train further"
            )
        if not fresh:
            _check_newest(ckpt, run_dir)
    else:
        run_dir = Path(run_dir) if run_dir else _default_run_dir(cfg)
        fresh = True
    metrics_path = run_dir / "metrics.jsonl"
    main = devices.is_main()  # the other processes of a multi-host run write nothing
    if fresh and main:  # every input is checked before the folder is touched
        io.check_output_dir(run_dir, "run folder", "run", _hint(run_dir), overwrite)
    records = [] if fresh else read_metrics(metrics_path, max_step=ckpt.step)  # up to it
    if not fresh:
        _check_records(records, metrics_path, ckpt)
    if dataset is None:
        dataset = load_dataset(cfg, ckpt.norm if ckpt else None, progress)
    lock = None
    started = []  # set once the first step has run
    try:  # from the claim on: a Ctrl-C anywhere leaves no folder of a run that never started
        if main and fresh:  # claim_dir removes a folder it made if it is stopped inside
            lock = io.claim_dir(run_dir, "run folder", "run", _hint(run_dir), overwrite)
        elif main:
            lock = io.FolderLock(run_dir, "run folder").acquire()
        # A run replaced by --overwrite waits aside until the new one has a checkpoint;
        # released before that (a failure, Ctrl-C), the lock puts it back as it was.
        saved = lock.discard_replaced if lock is not None else lambda: None
        return _train(
            cfg, run_dir, ckpt, dataset, records, stop_at, progress, t_start, started, saved
        )
    except BaseException:
        if fresh and lock is not None and not started:
            lock.abandon()  # a run that never started leaves the folder as it found it
        raise
    finally:
        if lock is not None:
            lock.release()


def _train(cfg, run_dir, ckpt, dataset, records, stop_at, progress, t_start, started, saved):
    """The body of `run`, inside the run folder's lock; `saved()` after each checkpoint."""
    k_init, k_train, _ = jax.random.split(jax.random.key(cfg.seed), 3)
    main = devices.is_main()  # process 0 writes the run folder
    if main:
        checkpoint.remove_partial(run_dir)
    sums: dict[str, float] = {}
    count = 0
    if ckpt is not None:
        state = TrainState(ckpt.params, ckpt.opt_state, jnp.asarray(ckpt.step, jnp.int32))
        key = ckpt.key
        start = ckpt.step
        sums, count = dict(ckpt.log_window["sums"]), int(ckpt.log_window["count"])
    else:
        state = init_state(k_init, cfg)
        key = k_train
        start = 0
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    mesh = devices.training_mesh(cfg.batch_size)
    dataset = dataclasses.replace(dataset, device=devices.replicate(dataset.device, mesh))
    train_step = TrainStep(cfg, dataset, mesh)
    state = train_step.place(state)
    parallel = {
        "devices": mesh.size, "processes": jax.process_count(),
        "global_batch": cfg.batch_size, "per_device_batch": train_step.per_device_batch,
    }  # fmt: skip
    metrics_path = run_dir / "metrics.jsonl"
    if main:
        io.write_json(run_dir / "config.json", {**config_to_dict(cfg), "parallel": parallel},
                      allow_nan=True)  # fmt: skip
        io.write_text_atomic(metrics_path, "".join(json.dumps(r) + "\n" for r in records))

    traces_before = train_step.trace_count
    evaluator = Evaluator(cfg, dataset)
    val_t = dataset.val_idx_V
    if len(val_t) > cfg.data.val_windows:
        val_t = val_t[np.linspace(0, len(val_t) - 1, cfg.data.val_windows).round().astype(int)]

    t_first = None
    bar = tqdm(total=end, initial=start, desc=cfg.name, unit="step", disable=not progress)

    def handle(step: int, metrics: dict) -> None:
        nonlocal sums, count
        fetched = jax.device_get(metrics)
        values = {k: float(fetched[k]) for k in ("loss", *LOSS_TERMS, "grad_norm", "lr")}
        check_finite(step, values, cfg.optim.lr)
        for k, v in values.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:  # a stop_at keeps its window
            mean = {k: v / count for k, v in sums.items()}
            rate = (step - start - 1) / (time.perf_counter() - t_first) if t_first else 0.0
            record = {"step": step, "split": "train", **mean, "steps_per_s": rate}
            records.append(record)
            if main:
                with metrics_path.open("a") as f:
                    f.write(json.dumps(record) + "\n")
            bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", *LOSS_TERMS)}, refresh=False)
            sums, count = {}, 0

    def validate(step: int, params: Any) -> None:
        if not len(val_t):
            return
        record = {"step": step, "split": "val", **evaluator.summary(params, val_t)}
        records.append(record)
        if main:
            with metrics_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
            plots.loss_curves(records, run_dir / "loss_curves.png", title=run_dir.name)

    pending = None
    for i in range(start, end):
        state, metrics = train_step(state, key)
        started.append(i)
        if t_first is None:
            jax.block_until_ready(metrics)
            t_first = time.perf_counter()
        # Fetch the previous step's metrics only now, with this step already dispatched.
        if pending is not None:
            handle(*pending)
        pending = (i + 1, metrics)
        step = i + 1
        due_ckpt = step % cfg.ckpt_every == 0 or step == end
        due_eval = step % cfg.eval_every == 0 or step == cfg.steps
        if due_ckpt or due_eval:
            handle(*pending)  # the NaN guard sees this step before anything is saved
            pending = None
            if due_eval:
                validate(step, optim.policy_params(state.params, state.opt_state))
            if due_ckpt and main:
                params, opt_state = devices.to_host((state.params, state.opt_state))
                checkpoint.save_checkpoint(
                    run_dir, step, params, opt_state, key, cfg, dataset.norm,
                    log_window={"sums": sums, "count": count, "records": len(records)},
                )  # fmt: skip
                checkpoint.prune_checkpoints(
                    run_dir, cfg.keep_checkpoints, protect=dagger.round_starts(cfg)
                )
                saved()
    if pending is not None:
        handle(*pending)
    bar.close()
    steps_done = end - start
    elapsed = time.perf_counter() - t_first if t_first else 0.0
    steps_per_s = (steps_done - 1) / elapsed if steps_done > 1 and elapsed > 0 else 0.0
    if main:
        plots.loss_curves(records, run_dir / "loss_curves.png", title=run_dir.name)

    report = None
    if end == cfg.steps:
        report = {
            "run_dir": str(run_dir),
            "config": cfg.name,
            "step": end,
            "first_step": start,
            "steps_per_s": steps_per_s,
            "samples_per_s": steps_per_s * cfg.batch_size,
            "wall_s": time.perf_counter() - t_start,
            # CPU seconds of the process (all threads): on a shared machine, wall time alone
            # says little about what the same run takes on an idle one.
            "process_cpu_s": time.process_time(),
            "train_step_traces": train_step.trace_count - traces_before,
            "device": str(jax.devices()[0].device_kind),
            **parallel,
            "calligrax_version": calligrax.__version__,
            "offline": offline_report(
                evaluator, optim.policy_params(state.params, state.opt_state), dataset
            ),
        }
        if main:
            io.write_json(run_dir / REPORT, report, allow_nan=True)
            io.write_text_atomic(run_dir / "REPORT.md", report_markdown(report, cfg))
    traces = train_step.trace_count - traces_before
    return RunResult(run_dir, state, end, report, steps_per_s, traces)
