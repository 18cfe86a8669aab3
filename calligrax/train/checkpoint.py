"""Training checkpoints: one directory per step, written atomically, refused when they do not fit.

A run folder holds `ckpt_<step:08d>/` directories, each with

  `arrays.npz`  every array leaf, named by its key path: `params['latent_head']['w']`, ...,
                `opt_state[1].mu` (the optimizer works on the flat parameter vector, see
                `optim.ParamLayout`), ..., and `key` (the raw data of the training PRNG key,
                `jax.random.key_data`; its implementation is in meta.json);
  `meta.json`   the whole training config (`config_to_dict`), the normalization, the
                step, the calligrax version, the SHA-256 of arrays.npz and every leaf's shape
                and dtype.

A checkpoint is written into a temporary directory beside its final place and renamed into
it (`os.replace`), so a crash leaves either the whole checkpoint or none: the newest complete
`ckpt_*` is always loadable. Loading rebuilds the pytree structure from the saved config
(`model.init_policy` and the optimizer of `optim.make_optimizer`, both under
`jax.eval_shape`, so nothing is computed) and fills it leaf by leaf, by key path; a missing,
extra or reshaped leaf, a checksum mismatch or a model config that differs from the one the
caller expects is a `CheckpointError` naming it.

A run that chooses its policy among its checkpoints (DAgger, `train.dagger.choose`) writes
`best.json` beside them; `resolve_policy` and `<run>/best` give that checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

import calligrax
from calligrax.errors import CheckpointError, ConfigError
from calligrax.policy import model, normalize
from calligrax.policy.config import ModelConfig
from calligrax.train import optim
from calligrax.train.config import TrainConfig, config_from_dict, config_to_dict

FORMAT = 1
ARRAYS_FILE = "arrays.npz"
META_FILE = "meta.json"
BEST_FILE = "best.json"
"""A run folder's chosen checkpoint: {"step": ..., ...} (`resolve_policy`)."""
_CKPT_RE = re.compile(r"^ckpt_(\d{8})$")


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
      path: its `ckpt_<step>` directory.
      step: number of optimizer updates done.
      params: policy parameters (`model.init_policy` structure), device arrays.
      opt_state: optimizer state (`optim.make_optimizer` structure).
      key: the training PRNG key (per-step keys are `fold_in(key, step)`).
      config: the `TrainConfig` it was trained with.
      norm: the normalization of its training data.
      version: calligrax version that wrote it.
      log_window: the metrics of the steps since the last metrics.jsonl record ({"sums":
        per-term sums, "count": steps}), so that a resume logs what the run would have.
    """

    path: Path
    step: int
    params: Any
    opt_state: Any
    key: jax.Array
    config: Any
    norm: normalize.Normalization
    version: str
    log_window: dict = dataclasses.field(default_factory=lambda: {"sums": {}, "count": 0})

    @property
    def policy_params(self) -> Any:
        """The parameters the policy acts with (`optim.policy_params`: the moving average
        where the run keeps one)."""
        return optim.policy_params(self.params, self.opt_state)


def checkpoint_dir(run_dir: str | os.PathLike, step: int) -> Path:
    """`run_dir/ckpt_<step:08d>`."""
    return Path(run_dir) / f"ckpt_{int(step):08d}"


def step_of(path: str | os.PathLike) -> int:
    """The step a `ckpt_<step>` directory's name says."""
    return int(_CKPT_RE.match(Path(path).name).group(1))


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The complete checkpoints of a run folder (those with a meta.json), oldest first."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [
        (int(m.group(1)), p)
        for p in run_dir.iterdir()
        if (m := _CKPT_RE.match(p.name)) and (p / META_FILE).is_file()
    ]
    return [p for _, p in sorted(found)]


def resolve(path: str | os.PathLike) -> Path:
    """A checkpoint directory from itself, from `<run>/latest`, from `<run>/best` (the run's
    chosen one, `resolve_policy`), or from a run folder (its newest).

    Raises:
      CheckpointError: nothing there, a run folder without a complete checkpoint, or a `best`
        of a run that chose none.
    """
    path = Path(path)
    if path.name == "best" and not (path / META_FILE).is_file():
        return _chosen(path.parent, required=True)
    if path.name == "latest":
        path = path.parent
    if (path / META_FILE).is_file():
        return path
    if not path.exists():
        raise CheckpointError(
            f"checkpoint {path} does not exist: pass a run folder or a ckpt_* dir"
        )
    found = list_checkpoints(path)
    if not found:
        raise CheckpointError(
            f"{path} holds no complete checkpoint (no ckpt_<step>/{META_FILE}): pass a run folder "
            "of `python -m calligrax.train` or one of its ckpt_* directories"
        )
    return found[-1]


def resolve_policy(path: str | os.PathLike) -> Path:
    """The checkpoint a run offers as its policy: a run folder's chosen one (`best.json`) where
    it chose one, else as `resolve` (its newest, or the checkpoint named)."""
    chosen = _chosen(Path(path), required=False)
    return chosen if chosen is not None else resolve(path)


def _chosen(run_dir: Path, required: bool) -> Path | None:
    """The checkpoint `run_dir/best.json` names (None, or an error if `required`, without one)."""
    best = run_dir / BEST_FILE
    if not best.is_file():
        if required:
            raise CheckpointError(
                f"{run_dir} chose no checkpoint (no {BEST_FILE}; DAgger runs choose one when "
                "their last round is done): pass the run folder, <run>/latest or a ckpt_* dir"
            )
        return None
    try:
        step = int(json.loads(best.read_text())["step"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{best} is unreadable ({e}): delete it to use the newest") from e
    path = checkpoint_dir(run_dir, step)
    if not (path / META_FILE).is_file():
        raise CheckpointError(
            f"{best} chooses {path.name}, which is missing: restore it, or delete {BEST_FILE} "
            "to use the newest checkpoint"
        )
    return path


def _flatten(prefix: str, tree: Any) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {prefix + jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(functools.partial(f.read, 1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    params: Any,
    opt_state: Any,
    key: jax.Array,
    config: Any,
    norm: normalize.Normalization,
    log_window: dict | None = None,
) -> Path:
    """Writes `run_dir/ckpt_<step>` atomically (replacing one of the same step) and returns it.

    Args:
      run_dir: the run folder (must exist).
      step: optimizer updates done.
      params, opt_state: pytrees of arrays (fetched to the host here).
      key: the training PRNG key (a typed key array).
      config: the `TrainConfig`.
      norm: the normalization of the training data.
      log_window: the metrics not yet logged (`Checkpoint.log_window`).
    """
    run_dir = Path(run_dir)
    final = checkpoint_dir(run_dir, step)
    arrays = {
        **_flatten("params", params),
        **_flatten("opt_state", opt_state),
        "key": np.asarray(jax.random.key_data(key)),
    }
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=run_dir))
    try:
        np.savez(tmp / ARRAYS_FILE, **arrays)
        meta = {
            "format": FORMAT,
            "calligrax_version": calligrax.__version__,
            "step": int(step),
            "config": config_to_dict(config),
            "normalization": norm.to_dict(),
            "key_impl": str(jax.random.key_impl(key)),
            "arrays_sha256": _sha256(tmp / ARRAYS_FILE),
            "leaves": {
                k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()
            },
            "log_window": log_window or {"sums": {}, "count": 0},
        }
        meta["meta_sha256"] = _meta_sha256(meta)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1, ensure_ascii=False) + "\n")
        tmp.chmod(0o755)  # mkdtemp makes it private
        if final.exists():
            # os.replace cannot replace a non-empty directory: move the old one aside first.
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old.", dir=run_dir))
            os.replace(final, old / final.name)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return final


def prune_checkpoints(run_dir: str | os.PathLike, keep: int, protect: Sequence[int] = ()) -> None:
    """Deletes all but the newest `keep` checkpoints of a run folder (keep = 0: keep all),
    never those at the steps in `protect`."""
    if keep > 0:
        for path in list_checkpoints(run_dir)[:-keep]:
            if int(_CKPT_RE.match(path.name).group(1)) not in protect:
                shutil.rmtree(path)


def _meta_sha256(meta: dict) -> str:
    """The checksum of a meta.json's content (every field but the checksum itself)."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def remove_partial(run_dir: str | os.PathLike) -> None:
    """Removes the temporary folders of checkpoints whose writing was killed (`.ckpt_*`)."""
    for path in Path(run_dir).glob(".ckpt_*"):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)


_META_FIELDS = ("format", "step", "config", "normalization", "key_impl", "arrays_sha256", "leaves")


def _count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _log_window(x: Any) -> bool:
    return (
        isinstance(x, dict)
        and isinstance(x.get("sums"), dict)
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in x["sums"].values())
        and _count(x.get("count"))
        and ("records" not in x or _count(x["records"]))
    )


_META_CHECKS = (
    ("step", _count, "an integer >= 0"),
    ("config", lambda x: isinstance(x, dict), "a JSON object"),
    ("normalization", lambda x: isinstance(x, dict), "a JSON object"),
    ("key_impl", lambda x: isinstance(x, str), "a string"),
    ("arrays_sha256", lambda x: isinstance(x, str) and re.fullmatch("[0-9a-f]{64}", x) is not None,
     "64 hex digits"),
    ("leaves", lambda x: isinstance(x, dict), "a JSON object"),
    ("log_window", _log_window, '{"sums": {term: number}, "count": int >= 0, "records": int >= 0}'),
    ("calligrax_version", lambda x: isinstance(x, str), "a string"),
    ("meta_sha256", lambda x: isinstance(x, str), "a string"),
)  # fmt: skip
"""meta.json's fields as read back: (name, valid(value), what is valid)."""


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def read_meta(path: str | os.PathLike) -> dict:
    """The meta.json of a checkpoint (or of the newest one of a run folder)."""
    path = resolve(path)
    try:
        meta = json.loads((path / META_FILE).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path / META_FILE} is unreadable or not JSON: {err}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(
            f"{path / META_FILE} holds no JSON object: not a calligrax checkpoint"
        )
    missing = [k for k in _META_FIELDS if k not in meta]
    if missing:
        raise CheckpointError(
            f"{path / META_FILE} lacks {', '.join(missing)}: not a calligrax checkpoint"
        )
    if meta["format"] != FORMAT:
        raise CheckpointError(
            f"{path / META_FILE} has format {meta['format']!r}; this calligrax reads format {FORMAT}"
        )
    for name, valid, expected in _META_CHECKS:
        if name in meta and not valid(meta[name]):
            raise CheckpointError(
                f"{path / META_FILE}: {name} is {_short(meta[name])}, expected {expected}: the "
                "file was changed or damaged; load an older ckpt_*"
            )
    # Checkpoints written before the metadata had a checksum have none to check.
    if "meta_sha256" in meta and meta["meta_sha256"] != _meta_sha256(meta):
        raise CheckpointError(
            f"{path / META_FILE} does not match its own checksum (meta_sha256): the file was "
            "changed or damaged; load an older ckpt_*"
        )
    return meta


def _config_of(meta: dict, path: Path) -> TrainConfig:
    try:
        return config_from_dict(meta["config"])
    except ConfigError as err:
        raise CheckpointError(f"{path / META_FILE}: its config does not load: {err}") from None


def read_config(path: str | os.PathLike) -> TrainConfig:
    """The training config of a checkpoint (or of a run folder's newest), from meta.json alone."""
    path = resolve(path)
    return _config_of(read_meta(path), path)


def model_differences(saved: ModelConfig, expected: ModelConfig) -> list[str]:
    """`model.<field>=<saved> (expected <expected>)` for every field where the two differ."""
    return [
        f"model.{f.name}={getattr(saved, f.name)!r} (expected {getattr(expected, f.name)!r})"
        for f in dataclasses.fields(ModelConfig)
        if getattr(saved, f.name) != getattr(expected, f.name)
    ]


def _templates(config: Any) -> tuple[Any, Any]:
    """(params, opt_state) of `config` as pytrees of shape/dtype specs (nothing computed)."""
    params = jax.eval_shape(
        functools.partial(model.init_policy, cfg=config.model), jax.random.key(0)
    )
    layout = optim.ParamLayout.of(params)
    optimizer = optim.make_optimizer(config.optim, config.steps, layout)
    opt_state = jax.eval_shape(optimizer.init, jax.ShapeDtypeStruct((layout.size,), np.float32))
    return params, opt_state


def _fill(prefix: str, template: Any, arrays: dict[str, np.ndarray], where: Path) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    filled = []
    for path, spec in leaves:
        name = prefix + jax.tree_util.keystr(path)
        value = arrays[name]
        if value.shape != spec.shape or value.dtype != spec.dtype:
            raise CheckpointError(
                f"{where}: array {name} is {value.dtype}{list(value.shape)}; the config needs "
                f"{spec.dtype}{list(spec.shape)}"
            )
        filled.append(jax.numpy.asarray(value))
    return jax.tree_util.tree_unflatten(treedef, filled)


def load_checkpoint(path_or_run_dir: str | os.PathLike, expect_config: Any = None) -> Checkpoint:
    """Loads a checkpoint (a ckpt_* directory, or the newest of a run folder).

    Args:
      path_or_run_dir: the checkpoint directory, a run folder, or `<run folder>/latest`.
      expect_config: a `TrainConfig` or `ModelConfig` the checkpoint must match:
        its model fields must all be equal (a different architecture cannot take these
        weights; the other sections may differ, e.g. more steps on resume).

    Raises:
      CheckpointError: a missing or corrupt file, a model config other than the expected one
        (naming the fields), or arrays whose names or shapes do not fit the saved config.
    """
    path = resolve(path_or_run_dir)
    meta = read_meta(path)
    config = _config_of(meta, path)
    if expect_config is not None:
        expected = getattr(expect_config, "model", expect_config)
        diff = model_differences(config.model, expected)
        if diff:
            raise CheckpointError(
                f"checkpoint {path} was trained with a different model: {'; '.join(diff)}"
            )

    arrays_path = path / ARRAYS_FILE
    if not arrays_path.is_file():
        raise CheckpointError(f"checkpoint {path} lacks {ARRAYS_FILE}")
    if _sha256(arrays_path) != meta["arrays_sha256"]:
        raise CheckpointError(
            f"{arrays_path} does not match the checksum in its {META_FILE}: the file is corrupt "
            "or partial; load an older ckpt_* of the run"
        )
    try:
        with np.load(arrays_path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"{arrays_path} is unreadable: {err}") from None

    if "press_compression" not in meta.get("normalization", {}):
        raise CheckpointError(
            f"checkpoint {path} is from before the pen had its sprung holder (its policy does not "
            "sense the compression): train a new one with make train"
        )
    params_spec, opt_spec = _templates(config)
    wanted = set(_flatten_names("params", params_spec)) | set(_flatten_names("opt_state", opt_spec))
    wanted.add("key")
    missing, extra = sorted(wanted - set(arrays)), sorted(set(arrays) - wanted)
    if missing or extra:
        raise CheckpointError(
            f"checkpoint {path} does not fit its config: missing arrays {missing[:3]}"
            f"{' ...' if len(missing) > 3 else ''}, unexpected arrays {extra[:3]}"
            f"{' ...' if len(extra) > 3 else ''}"
        )
    params = _fill("params", params_spec, arrays, path)
    opt_state = _fill("opt_state", opt_spec, arrays, path)
    try:
        key = jax.random.wrap_key_data(arrays["key"], impl=meta["key_impl"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: bad PRNG key data: {err}") from None
    try:
        norm = normalize.Normalization.from_dict(meta["normalization"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path / META_FILE}: bad normalization: {err}") from None
    return Checkpoint(
        path=path,
        step=int(meta["step"]),
        params=params,
        opt_state=opt_state,
        key=key,
        config=config,
        norm=norm,
        version=str(meta.get("calligrax_version", "")),
        log_window=meta.get("log_window", {"sums": {}, "count": 0}),
    )


def _flatten_names(prefix: str, tree: Any) -> list[str]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [prefix + jax.tree_util.keystr(p) for p, _ in leaves]
