"""Platform defaults that calligrax applies before jax starts.

With jax 0.10 on the CPU, XLA's fusion emitters make MJX graphs pathologically slow
(`mjx.kinematics` vmapped over 64: 1628 ms with them, 0.67 ms without; compile of a
100-step scan: 225 s vs 12 s). The flag only affects XLA's CPU backend, so setting it
leaves the GPU path untouched.

On the GPU (jaxlib 0.11.2, H100) XLA's Triton GEMM fusion aborts the process while compiling
the policy's rollout ("triton_tiling_propagation.cc: Check failed: subdim_size_accumulator ==
dim_size (256 vs. 32)"), so `--xla_gpu_enable_triton_gemm=false` is set as well (cuBLAS
does those matmuls; the flag is known to, and ignored by, the CPU backend).

A user's own choice of either flag in XLA_FLAGS always wins.

On the CPU jax makes two host devices of the cores (`split_cpu`) unless the user chose a
number: a training step split over them runs 1.5 times as fast on a 2-core machine; rollouts
keep to the first (docs/decisions.md#cpu-devices).

Compiled programs are kept in a persistent cache (`configure_cache`), so a second
evaluation or training of the same shapes does not compile again.

Ctrl-C of a command (`python -m calligrax...`) prints "interrupted" and exits 130 whenever it
comes: while the command imports (`exit_on_early_interrupt`) and after (`calligrax.cli`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

CPU_FAST_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FLAG_NAME = "xla_cpu_use_fusion_emitters"
GPU_SAFE_FLAG = "--xla_gpu_enable_triton_gemm=false"
_GPU_FLAG_NAME = "xla_gpu_enable_triton_gemm"
CPU_DEVICES = 2
"""The host devices jax makes of the CPU unless the user chose a number (`split_cpu`)."""
_CPU_DEVICES_FLAG = "xla_force_host_platform_device_count"
_CPU_DEVICES_ENV = "JAX_NUM_CPU_DEVICES"
_cpu_split = [False]


def _version(dist: str) -> tuple[int, ...] | None:
    from importlib import metadata  # noqa: PLC0415

    try:
        text = metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def flag_supported() -> bool:
    """Whether the installed jaxlib's XLA knows the flag (it aborts on unknown XLA_FLAGS).

    The flag exists in the XLA of jaxlib 0.10 (the CPU stack we test on); the XLA of jaxlib
    0.11 (seen on the GPU machine) no longer accepts it and aborts the process. Read from the
    package metadata, without importing jax (the flag must be set before jax starts).
    """
    version = _version("jaxlib")
    return version is not None and version < (0, 11)


def configure_xla(environ: dict[str, str] | None = None) -> str:
    """Adds the CPU fast-path and GPU flags to XLA_FLAGS unless the user already set them.

    Args:
      environ: the environment to edit (default `os.environ`).

    Returns:
      The resulting XLA_FLAGS value.
    """
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if _FLAG_NAME not in flags and flag_supported():
        flags = f"{flags} {CPU_FAST_FLAG}".strip()
    if _GPU_FLAG_NAME not in flags:
        flags = f"{flags} {GPU_SAFE_FLAG}".strip()
    env["XLA_FLAGS"] = flags
    return flags


def cpu_cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cpu_devices() -> int:
    """`CPU_DEVICES`, or as many as the cores this process may run on where they are fewer."""
    return max(1, min(CPU_DEVICES, cpu_cores()))


def split_cpu(environ: dict[str, str] | None = None) -> bool:
    """Has jax make `cpu_devices()` host devices of the CPU, unless the user chose a number
    (XLA_FLAGS' device count, JAX_NUM_CPU_DEVICES or jax's config) or jax has started its
    backends; returns whether it did (`cpu_split`)."""
    env = os.environ if environ is None else environ
    count = cpu_devices()
    if _CPU_DEVICES_FLAG in env.get("XLA_FLAGS", "") or _CPU_DEVICES_ENV in env or count < 2:
        return False
    import jax  # noqa: PLC0415  (after configure_xla: the flags are read when jax starts)

    if jax.config.jax_num_cpu_devices != -1:
        return False
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # jax has started: its devices stay as they are
        return False
    _cpu_split[0] = True
    return True


def cpu_split() -> bool:
    """Whether the CPU's host devices are `split_cpu`'s (not the user's choice)."""
    return _cpu_split[0]


CACHE_ENV = "CALLIGRAX_CACHE"
"""The folder of the compilation cache (default `~/.cache/calligrax/jax`, under
XDG_CACHE_HOME where that is set); `off` turns the cache off."""


def cache_dir(environ: dict[str, str] | None = None) -> str | None:
    """The persistent compilation cache's folder, or None: off, or not writable."""
    env = os.environ if environ is None else environ
    chosen = env.get(CACHE_ENV)
    if chosen is not None and chosen.strip().lower() in ("off", "0", "none", ""):
        return None
    if chosen is None:
        root = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        chosen = os.path.join(root, "calligrax", "jax")
    try:
        os.makedirs(chosen, exist_ok=True)
    except OSError:
        return None
    return chosen if os.access(chosen, os.W_OK | os.X_OK) else None


def configure_cache(environ: dict[str, str] | None = None) -> str | None:
    """Points JAX's persistent compilation cache at `cache_dir()` unless the user set
    JAX_COMPILATION_CACHE_DIR; returns the folder in use (None: no cache). A folder that
    cannot be written leaves the cache off: nothing fails for want of it."""
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return env["JAX_COMPILATION_CACHE_DIR"]
    folder = cache_dir(env)
    if folder is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = folder
        # Every program worth keeping: the default skips those under a second to compile.
        env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    return folder


def use_cache(folder: str | None) -> None:
    """Tells jax of the cache folder, also where jax was imported before calligrax."""
    if folder is None:
        return
    import jax  # noqa: PLC0415  (after configure_xla: the flags are read when jax starts)

    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")),
    )


def import_mjx_quietly() -> None:
    """Imports `mujoco.mjx` with its start-up prints silenced.

    mujoco-mjx prints "Failed to import warp" to stdout when the optional MuJoCo Warp
    backend is absent, which it always is here (calligrax uses the JAX implementation);
    the message would otherwise lead every CLI's output.
    """
    import contextlib  # noqa: PLC0415
    import io  # noqa: PLC0415

    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx  # noqa: F401, PLC0415


INTERRUPTED = 130
"""The exit status of a command stopped by Ctrl-C (128 + SIGINT), as shells report it."""
TERMINATED = 143
"""The exit status of a command stopped by SIGTERM (128 + SIGTERM): `kill`, a batch queue."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as Ctrl-C is, so that the same clean-up runs as it unwinds."""


def exit_interrupted(terminated: bool = False) -> None:
    """Prints "interrupted" (or "terminated") and ends the process with `INTERRUPTED` (or
    `TERMINATED`) at once.

    `os._exit`, not `sys.exit`: a Ctrl-C that lands while XLA compiles leaves jaxlib's
    objects so that the interpreter's teardown dies of SIGSEGV (exit -11 instead of 130);
    nothing is left to tear down that matters (files are written atomically, folders and
    locks are cleaned up as the KeyboardInterrupt unwinds).
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os.write(2, b"terminated\n" if terminated else b"interrupted\n")
    os._exit(TERMINATED if terminated else INTERRUPTED)


def _interrupted_now(signum, frame) -> None:
    exit_interrupted(signum == signal.SIGTERM)


def _terminate(signum, frame) -> None:
    raise Terminated()


def _run_as_command() -> bool:
    """Whether this process is `python -m calligrax...`, still importing its module (Python
    sets sys.argv[0] to "-m" while it does)."""
    if sys.argv[:1] != ["-m"]:
        return False
    args = list(getattr(sys, "orig_argv", []))
    for k, arg in enumerate(args):
        name = args[k + 1] if arg == "-m" and k + 1 < len(args) else arg[2:]
        if arg.startswith("-m"):
            return name.split(".")[0] == "calligrax"
    return False


def exit_on_early_interrupt() -> None:
    """While a `python -m calligrax...` command imports, Ctrl-C exits at once (there is
    nothing to clean up yet) instead of a traceback; `calligrax.cli.run_main` takes over.
    A SIGINT the parent ignores (a background job) stays ignored; a library import changes
    nothing."""
    if not (_run_as_command() and threading.current_thread() is threading.main_thread()):
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupted_now)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _interrupted_now)


def take_interrupts() -> None:
    """From here on Ctrl-C raises KeyboardInterrupt and SIGTERM `Terminated` (so that folders
    and locks are cleaned up as it unwinds), also one that lands where Python would swallow
    it: in a garbage collection callback or a `__del__` (jax has both), it is raised again
    just after."""
    if signal.getsignal(signal.SIGINT) is _interrupted_now:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if threading.current_thread() is threading.main_thread() and signal.getsignal(
        signal.SIGTERM
    ) in (signal.SIG_DFL, _interrupted_now):
        signal.signal(signal.SIGTERM, _terminate)
    if getattr(sys.unraisablehook, "_calligrax", False):
        return
    previous = sys.unraisablehook

    swallowed = threading.Event()
    which = [signal.SIGINT]
    main = threading.main_thread().ident

    def send_again() -> None:
        while True:
            swallowed.wait()
            swallowed.clear()
            time.sleep(0.02)  # the hook has returned by then
            signal.pthread_kill(main, which[0])

    # Sent again from a thread waiting for it: one raised (or a thread started) in the hook
    # would be lost as well.
    threading.Thread(target=send_again, name="calligrax-interrupts", daemon=True).start()

    def hook(unraisable) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            terminated = isinstance(unraisable.exc_value, Terminated)
            which[0] = signal.SIGTERM if terminated else signal.SIGINT
            swallowed.set()
            return
        previous(unraisable)

    hook._calligrax = True
    sys.unraisablehook = hook
