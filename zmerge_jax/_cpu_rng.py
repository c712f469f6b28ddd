"""Threefry on the CPU as one fused kernel instead of a rolled loop (same bits, about 2x faster steps).

JAX lowers ``threefry2x32`` on the CPU as a 5-iteration ``while`` loop (to keep compile times down), so
every random draw or key split costs a loop with several unfused kernels per iteration, in every step
of every environment. Its other platforms use the unrolled form, which XLA fuses into one elementwise
kernel. Both compute the same Threefry-2x32 hash, so every random number is bit-identical; only the
compiled code changes (and compiles faster here).

The swap goes through private JAX internals (``jax._src``) and, since a lowering is registered per
primitive, it holds for every CPU program of the process, not only zmerge's (the same bits everywhere).
So it is guarded:

- it is registered only on the JAX versions it was checked on (``TESTED_JAX``, the minor versions of
  ``constraints.txt``); on any other version, or if the internals moved, the default lowering stays (slower,
  the same results) and a ``RuntimeWarning`` says so;
- ``ZMERGE_DEFAULT_THREEFRY=1`` in the environment keeps JAX's own lowering (e.g. when zmerge is imported
  into a program that should not be touched);
- ``tests/test_jax.py`` fails when it is not registered on the pinned JAX, and checks the bits against
  the rolled loop.

Registered once, on import of ``zmerge_jax``.
"""
from __future__ import annotations

import os
import warnings

TESTED_JAX = ((0, 10),)  # (major, minor) of the JAX releases whose internals this was checked against
OPT_OUT_ENV = "ZMERGE_DEFAULT_THREEFRY"


def jax_minor(version: str) -> tuple[int, int]:
    """(major, minor) of a version string such as ``0.10.2`` or ``0.10.3.dev20270101``."""
    major, minor = version.split(".")[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)


def use_unrolled_threefry_on_cpu() -> bool:
    """Register the unrolled Threefry lowering for the CPU; returns whether it was registered."""
    import jax

    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        return False
    if jax_minor(jax.__version__) not in TESTED_JAX:
        warnings.warn(f"zmerge: JAX {jax.__version__} is not one the fused CPU Threefry was checked on "
                      f"({', '.join('%d.%d' % v for v in TESTED_JAX)}); JAX's own lowering is kept (same random "
                      f"numbers, slower steps). Install the tested versions with `pip install -c constraints.txt`.",
                      RuntimeWarning, stacklevel=2)
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32
        mlir.register_lowering(threefry2x32.threefry2x32_p, threefry2x32._threefry2x32_lowering_rule,
                               platform="cpu")
    except (ImportError, AttributeError) as err:
        warnings.warn(f"zmerge: JAX {jax.__version__} moved the internals of its Threefry lowering ({err}); JAX's own "
                      f"lowering is kept (same random numbers, slower steps)", RuntimeWarning, stacklevel=2)
        return False
    return True


UNROLLED_THREEFRY = use_unrolled_threefry_on_cpu()
