"""SUMO-side settings that the zmerge ``Config`` does not carry, with validation, and the SUMO import.

Everything the two simulators share (road, demand, driver, step length, the collision gap factor) comes
from the zmerge ``Config``; this frozen dataclass holds only what SUMO needs on top.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

SUMO_EXTRA_HINT = "install the SUMO extra: pip install -e '.[sumo]' (eclipse-sumo, libsumo, sumolib)"
CACHE_ENV = "ZMERGE_SUMO_CACHE"
COLLISION_ACTIONS = ("remove", "teleport", "warn", "none")
DEPART_SPEEDS = ("max", "desired", "speedLimit", "avg", "last", "random")
PLACEMENT_FIELDS = ("pin_cpu",)  # how a run is placed on the machine: no result depends on them


class SumoNotAvailable(ImportError):
    """SUMO (libsumo, sumolib or the netconvert/sumo binaries) is not installed."""


class SettingsError(ValueError):
    """A SumoSettings value that cannot be used; the message names the field and what is allowed."""


def default_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "zmerge" / "sumo")


@dataclass(frozen=True)
class SumoSettings:
    """SUMO options of the twin (defaults: docs/scenario.md and docs/sumo_reference.md)."""

    cache_dir: str = ""              # where built scenarios are kept; "" = $ZMERGE_SUMO_CACHE or ~/.cache/zmerge/sumo
    collision_action: str = "remove"  # --collision.action; zmerge removes colliding vehicles
    time_to_teleport: float = -1.0   # --time-to-teleport, s; -1 = never (zmerge does not teleport stuck vehicles)
    depart_speed: str = ""           # departSpeed of every flow; "" = the config's traffic.depart_speed (max | desired)
    depart_pos: str = "base"         # departPos: back bumper at the lane start, as zmerge inserts
    av_speed_mode: int = 32          # speedMode of a controlled AV: all checks off, setSpeed applied exactly
    av_lane_change_mode: int = 0     # laneChangeMode of an AV whose lane changes the agent chooses
    lane_width: float = 3.2          # m, SUMO's default; the ramp starts mainline_lanes widths to the right (drawing only)
    length_tolerance: float = 0.01   # m, allowed difference between a built lane's length and the config
    pin_cpu: bool = True             # a seed's own process runs on one CPU core (evaluate.pin_to_core; speed only)

    def __post_init__(self):
        if self.collision_action not in COLLISION_ACTIONS:
            raise SettingsError(f"collision_action = {self.collision_action!r}; allowed: {', '.join(COLLISION_ACTIONS)}")
        if self.depart_speed and self.depart_speed not in DEPART_SPEEDS:
            raise SettingsError(f"depart_speed = {self.depart_speed!r}; allowed: \"\" (traffic.depart_speed), "
                                f"{', '.join(DEPART_SPEEDS)}")
        if not (self.time_to_teleport == -1.0 or self.time_to_teleport > 0):
            raise SettingsError(f"time_to_teleport = {self.time_to_teleport}; allowed: -1 (never) or > 0 s")
        if not 0 <= self.av_speed_mode < 2 ** 7:
            raise SettingsError(f"av_speed_mode = {self.av_speed_mode}; allowed: a SUMO speedMode bitset in [0, 127]")
        if not 0 <= self.av_lane_change_mode < 2 ** 12:
            raise SettingsError(f"av_lane_change_mode = {self.av_lane_change_mode}; allowed: a laneChangeMode bitset "
                                "in [0, 4095]")
        if not self.lane_width > 0:
            raise SettingsError(f"lane_width = {self.lane_width}; allowed: > 0 m")
        if not self.length_tolerance > 0:
            raise SettingsError(f"length_tolerance = {self.length_tolerance}; allowed: > 0 m")

    @property
    def cache_path(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir else default_cache_dir()

    def result_fields(self) -> dict:
        """Every setting but ``PLACEMENT_FIELDS`` (e.g. for a hash of what a result depends on)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in PLACEMENT_FIELDS}

    def scenario_fields(self) -> dict:
        """The settings that change the built files (everything but where they are kept and how a run is placed)."""
        return {k: v for k, v in self.result_fields().items() if k != "cache_dir"}


def import_sumo():
    """(libsumo, sumolib), or ``SumoNotAvailable`` naming the extra to install."""
    try:
        import libsumo
        import sumolib
    except ImportError as err:
        raise SumoNotAvailable(f"SUMO is not available ({err}); {SUMO_EXTRA_HINT}") from None
    return libsumo, sumolib


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary (``sumo``, ``netconvert``) from eclipse-sumo, or ``SumoNotAvailable``."""
    _, sumolib = import_sumo()
    path = sumolib.checkBinary(name)
    if not Path(path).is_file():
        raise SumoNotAvailable(f"the SUMO binary {name!r} was not found; {SUMO_EXTRA_HINT}")
    return path


def sumo_version() -> str:
    """SUMO's version string (part of the scenario hash: another SUMO may build another network)."""
    libsumo, _ = import_sumo()
    return str(libsumo.__version__) if hasattr(libsumo, "__version__") else "unknown"
