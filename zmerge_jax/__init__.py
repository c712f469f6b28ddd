"""zmerge_jax: a JAX-native vectorised on-ramp merging simulator (the Z-Merge scenario)."""
from zmerge_jax import _cpu_rng  # noqa: F401  (fused Threefry on the CPU, same bits; before any tracing)
from zmerge_jax.config import Config, ConfigError, load_config
from zmerge_jax.simulator import Simulator
from zmerge_jax.types import SimParams, SimState, VehicleControl, make_params

__all__ = ["Config", "ConfigError", "load_config", "Simulator", "SimParams", "SimState", "VehicleControl",
           "make_params"]
__version__ = "0.1.0"
