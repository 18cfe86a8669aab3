"""The suite runs on one CPU device, as it was written for: calligrax's split of the CPU into
two (docs/decisions.md#cpu-devices) is tested where it is named (`test_platform.py`,
`train/test_parallel.py`), whose subprocesses drop this setting."""

import os

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")
