"""Threefry on the CPU as one fused kernel instead of a rolled loop (same bits, about 2x faster steps).

JAX lowers ``threefry2x32`` on the CPU as a 5-iteration ``while`` loop (to keep compile times down), so
every random draw or key split costs a loop with several unfused kernels per iteration, in every step
of every environment. Its other platforms use the unrolled form, which XLA fuses into one elementwise
kernel. Both compute the same Threefry-2x32 hash, so every random number is bit-identical; only the
compiled code changes (and compiles faster here). Registered once, on import of ``zmerge_jax``; if a
JAX version moves these internals the default lowering stays in place (slower, same results).
"""
from __future__ import annotations


def use_unrolled_threefry_on_cpu() -> bool:
    """Register the unrolled Threefry lowering for the CPU; returns whether it was registered."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32
        mlir.register_lowering(threefry2x32.threefry2x32_p, threefry2x32._threefry2x32_lowering_rule,
                               platform="cpu")
    except (ImportError, AttributeError):  # pragma: no cover - a JAX without these internals
        return False
    return True


UNROLLED_THREEFRY = use_unrolled_threefry_on_cpu()
