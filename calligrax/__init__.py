"""calligrax: a simulated xArm7 learns Japanese calligraphy from demonstrations.

Importing calligrax turns off XLA's CPU fusion emitters (see `calligrax._platform`),
which makes MJX on the CPU about 100x faster with jax 0.10. It must happen before
jax creates its CPU backend, so import calligrax before you touch jax arrays. It also turns
on JAX's persistent compilation cache (`~/.cache/calligrax/jax`; `CALLIGRAX_CACHE=DIR` or
`off`). On the CPU it has jax make two devices of the cores, which training splits its batch
over (docs/decisions.md#cpu-devices); set XLA_FLAGS=--xla_force_host_platform_device_count=N
to choose.
"""

from calligrax import _platform

_platform.exit_on_early_interrupt()  # a command's Ctrl-C while jax and MuJoCo load
_platform.configure_xla()
_platform.split_cpu()
_platform.use_cache(_platform.configure_cache())
_platform.import_mjx_quietly()

__version__ = "0.1.0"
