"""Many devices: the processes of a multi-host run, the mesh of every device, data placement.

One host: nothing to launch; training shards its global batch over every local device and
evaluation its seeds (docs/decisions.md#many-devices). Several hosts: start the same command
once per host with

    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i python -m ...

(or under Slurm or Open MPI, which `jax.distributed.initialize` detects by itself when
`CALLIGRAX_DISTRIBUTED=1`). Process 0 writes the run folder; evaluation splits its episodes
over the processes, which pass them to process 0 through files beside the report folder (a
filesystem they share), and process 0 writes the report.
"""

from __future__ import annotations

import functools
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from calligrax import _platform, io
from calligrax.errors import CalligraxError, ConfigError

AXIS = "devices"
"""The mesh's one axis: training's batch and evaluation's seeds are split along it."""

ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


TIMEOUT_ENV = "CALLIGRAX_DISTRIBUTED_TIMEOUT"
"""Seconds a process waits for the others of a multi-host run (default 300)."""


@functools.cache
def initialize() -> None:
    """Joins the other processes of a multi-host run, once, when the environment says so
    (`ENV`, or `CALLIGRAX_DISTRIBUTED=1` for a cluster jax detects); else does nothing.

    Every setting is checked before jax sees it; a process other than 0 says that it waits
    for the coordinator, and gives up after `TIMEOUT_ENV` seconds.

    Raises:
      ConfigError: a missing or malformed setting, no cluster to detect, or a coordinator
        that did not answer in time.
    """
    given = [name for name in ENV if os.environ.get(name)]
    auto = os.environ.get("CALLIGRAX_DISTRIBUTED", "")
    if auto not in ("", "0", "1"):
        raise ConfigError(
            f"CALLIGRAX_DISTRIBUTED={auto!r}: set 1 (a cluster jax detects) or unset it"
        )
    if given and len(given) < len(ENV):
        missing = ", ".join(n for n in ENV if n not in given)
        raise ConfigError(f"{', '.join(given)} set but {missing} not: set all of {', '.join(ENV)}")
    if given:
        try:
            n, i = int(os.environ["JAX_NUM_PROCESSES"]), int(os.environ["JAX_PROCESS_ID"])
        except ValueError:
            raise ConfigError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers") from None
        if not 0 <= i < n:
            raise ConfigError(f"JAX_PROCESS_ID={i}: must be in [0, JAX_NUM_PROCESSES={n})")
        address = os.environ["JAX_COORDINATOR_ADDRESS"]
        host, port = coordinator(address)
        timeout_s = wait_timeout()
        if i != 0:
            _wait_for_coordinator(host, port, address, i, n, timeout_s)
        _cpu_collectives()
        jax.distributed.initialize(address, n, i, initialization_timeout=int(timeout_s))
    elif auto == "1":
        _cpu_collectives()
        try:
            jax.distributed.initialize(initialization_timeout=int(wait_timeout()))
        except (ValueError, RuntimeError) as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ConfigError(
                f"CALLIGRAX_DISTRIBUTED=1 but jax found no cluster to join ({reason}): run "
                f"under Slurm or Open MPI, or set {', '.join(ENV)}, or unset CALLIGRAX_DISTRIBUTED"
            ) from None


def coordinator(address: str) -> tuple[str, int]:
    """(host, port) of a `host:port` coordinator address (`[v6 address]:port` too).

    Raises:
      ConfigError: naming the address and what would be valid.
    """
    host, sep, port = address.strip().rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(
            f"JAX_COORDINATOR_ADDRESS={address!r}: expected host:port with a port in "
            "[1, 65535], e.g. host0:1234 (process 0's host)"
        )
    return host, int(port)


def wait_timeout() -> float:
    """`TIMEOUT_ENV`'s seconds (ConfigError unless a number in [1, 86400])."""
    text = os.environ.get(TIMEOUT_ENV, "300")
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 1 <= value <= 86400:
        raise ConfigError(f"{TIMEOUT_ENV}={text!r}: expected seconds in [1, 86400]")
    return value


def _wait_for_coordinator(host: str, port: int, address: str, i: int, n: int, timeout_s: float):
    """Waits until the coordinator accepts connections (jax itself would abort the process
    after its timeout, with a page of C++ stack): ConfigError after `timeout_s`."""
    start = time.monotonic()
    said = False
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0):
                return
        except OSError as err:
            reason = err.strerror or str(err) or type(err).__name__
        if time.monotonic() - start >= timeout_s:
            raise ConfigError(
                f"the coordinator at {address} (process 0) did not answer in {timeout_s:g} s "
                f"({reason}): start process 0 there, check JAX_COORDINATOR_ADDRESS, or wait "
                f"longer with {TIMEOUT_ENV}=SECONDS"
            )
        if not said:
            print(
                f"process {i} of {n}: waiting up to {timeout_s:g} s for the coordinator at "
                f"{address} (process 0) ...",
                file=sys.stderr,
                flush=True,
            )
            said = True
        time.sleep(0.5)


_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_compile_seconds = [0.0]


def _count_compile(event: str, duration: float, **_) -> None:
    if event in _COMPILE_EVENTS:
        _compile_seconds[0] += duration


jax.monitoring.register_event_duration_secs_listener(_count_compile)


def compile_seconds() -> float:
    """Seconds this process has spent tracing, lowering and compiling (or reading compiled
    programs from the persistent cache, `calligrax._platform.configure_cache`) so far."""
    return _compile_seconds[0]


def _cpu_collectives() -> None:
    """CPU processes reach each other through Gloo (GPUs use NCCL whatever this says)."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")


def check_shared_folder(given: bool, flag: str) -> None:
    """Refuses a multi-process run without `flag`: its processes must name one folder (their
    default folders' timestamps would differ)."""
    if jax.process_count() > 1 and not given:
        raise ConfigError(
            f"{jax.process_count()} processes: give every one the same {flag} on a filesystem "
            "they share"
        )


def is_main() -> bool:
    """Whether this is process 0, the one that writes files."""
    return jax.process_index() == 0


def mesh() -> Mesh:
    """A one-axis mesh of every device of every process."""
    return Mesh(np.asarray(jax.devices()), (AXIS,))


def training_mesh(batch_size: int) -> Mesh:
    """The mesh a training step splits `batch_size` over: every device; in one process on the
    CPU, whose devices are shares of its cores (`calligrax._platform.split_cpu`), the most
    of them whose number divides the batch."""
    every = jax.devices()
    if jax.default_backend() == "cpu" and jax.process_count() == 1:
        count = max(k for k in range(1, len(every) + 1) if batch_size % k == 0)
        every = every[:count]
    return Mesh(np.asarray(every), (AXIS,))


def rollout_mesh() -> Mesh:
    """A one-axis mesh of the devices a rollout splits its seeds over: this process's; only the
    first where they are calligrax's split of the CPU (`_platform.split_cpu`), over which a
    rollout runs no faster and compiles longer (docs/decisions.md#cpu-devices)."""
    local = jax.local_devices()
    if jax.default_backend() == "cpu" and _platform.cpu_split():
        local = local[:1]
    return Mesh(np.asarray(local), (AXIS,))


def split(total: int, what: str, m: Mesh) -> int:
    """`total` over the mesh's devices: the per-device share (ConfigError unless it divides)."""
    if total % m.size:
        raise ConfigError(
            f"{what}={total} does not split over {m.size} devices: give a multiple of {m.size}"
        )
    return total // m.size


def replicate(tree: Any, m: Mesh) -> Any:
    """Every array leaf of `tree` copied to every device of the mesh (no-op on one device)."""
    if m.size == 1:
        return tree
    sharding = NamedSharding(m, PartitionSpec())

    def put(x):
        if not isinstance(x, jax.Array | np.ndarray):
            return x
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.device_put(x, sharding)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(put, tree)


def batch_sharding(m: Mesh) -> NamedSharding | None:
    """The sharding of a leading batch axis over the mesh (None on one device)."""
    return None if m.size == 1 else NamedSharding(m, PartitionSpec(AXIS))


def to_host(tree: Any) -> Any:
    """`tree`'s array leaves as host arrays; a replicated array of several processes from its
    local copy."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return x

    return jax.device_get(jax.tree.map(get, tree))


def share(rows: np.ndarray) -> np.ndarray:
    """This process's share of `rows` (every `process_count()`-th from its index)."""
    return np.asarray(rows)[jax.process_index() :: jax.process_count()]


def gather_shares(tree: dict[str, Any], n: int, folder: Path, tag: str,
                  timeout_s: float = 3600.0) -> dict[str, np.ndarray] | None:  # fmt: skip
    """Every process's `share` of n rows back together on process 0, in the rows' order,
    through files: each other process writes its arrays (leading axis: its share) to
    `folder/<tag>.<process>.npz` (a filesystem they share) and gets None; process 0 reads them
    as they appear. One process: `tree` as host arrays. Raises `CalligraxError` when a share
    has not come after `timeout_s`."""
    count, me = jax.process_count(), jax.process_index()
    local = {k: np.asarray(v) for k, v in jax.device_get(tree).items()}
    if count == 1:
        return local
    if me != 0:
        io.write_atomic(folder / f"{tag}.{me}.npz", lambda f: np.savez(f, **local))
        return None
    out = {k: np.empty((n, *v.shape[1:]), v.dtype) for k, v in local.items()}
    for k, rows in out.items():
        rows[0::count] = local[k]
    for p in range(1, count):
        path = folder / f"{tag}.{p}.npz"
        wait_for(path, f"process {p}'s episodes", timeout_s)
        with np.load(path) as share:
            for k, rows in out.items():
                rows[p::count] = share[k]
    return out


def wait_for(path: Path, what: str, timeout_s: float = 3600.0) -> None:
    """Waits until `path` exists (written by another process); `CalligraxError` after
    `timeout_s`."""
    start = time.monotonic()
    while not path.exists():
        if time.monotonic() - start > timeout_s:
            raise CalligraxError(f"{what} ({path}) did not come in {timeout_s:g} s")
        time.sleep(0.5)
