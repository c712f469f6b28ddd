"""Import first in a benchmark: ``--host-devices N`` splits the CPU into N XLA devices (before JAX starts)."""
import os
import sys

if "--host-devices" in sys.argv:
    _n = sys.argv[sys.argv.index("--host-devices") + 1]
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}").strip()
