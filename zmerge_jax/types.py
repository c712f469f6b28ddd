"""Pure data: simulator parameters (vmappable pytrees) and state (fixed-shape vehicle slots).

Shapes use N = vehicle slots per environment (static) and L = number of lanes (lane 0 = ramp and
acceleration lane, lanes 1..L-1 = mainline, lane index + 1 = "left").
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from zmerge_jax.config import Config


# --------------------------------------------------------------------------------------------------
# Parameters: every number of the road, demand and driver as a float32 leaf, so any of them can be
# vmapped like a PRNG key (demand sweeps, penetration-rate sweeps, driver calibration).
# --------------------------------------------------------------------------------------------------
@struct.dataclass
class RoadParams:
    length: jax.Array          # () m, x of the exit
    warmup_end: jax.Array      # () m, start of the pre-merging zone
    merge_start: jax.Array     # () m, merging point (MP)
    accel_lane_end: jax.Array  # () m, dead end of lane 0
    ramp_start: jax.Array      # () m, start of the on-ramp (lane 0)
    speed_limit: jax.Array     # () m/s


@struct.dataclass
class TrafficParams:
    mainline_flow: jax.Array     # () veh/h per mainline lane
    ramp_flow: jax.Array         # () veh/h
    penetration_rate: jax.Array  # () probability of an AV


@struct.dataclass
class DriverParams:
    accel: jax.Array            # () m/s^2 IDM a
    decel: jax.Array            # () m/s^2 IDM b
    emergency_decel: jax.Array  # () m/s^2
    tau: jax.Array              # () s IDM T
    min_gap: jax.Array          # () m IDM s0 (initial per-vehicle value)
    delta: jax.Array            # () IDM exponent
    length: jax.Array           # () m
    max_speed: jax.Array        # () m/s vType maxSpeed
    speed_factor: jax.Array     # ()
    lc_assertive: jax.Array
    lc_speed_gain: jax.Array
    lc_keep_right: jax.Array
    lc_cooperative: jax.Array
    lc_cooperative_margin: jax.Array       # m
    lc_cooperative_speed: jax.Array        # (< 0: lc_cooperative)
    lc_strategic: jax.Array
    lc_lookahead_left: jax.Array
    speed_gain_threshold: jax.Array
    keep_right_time: jax.Array             # s
    keep_right_acceptance_time: jax.Array  # LC2013 legacy factor: acceptance = this x v0 / limit x max(1, v)
    overtake_right: jax.Array              # () 0/1
    congested_speed: jax.Array             # m/s
    sigma: jax.Array                       # () Krauss dawdling (driver.model=krauss)
    av_accel_max: jax.Array                # () m/s^2 caps the AVs' own accel (av_accel): agent.accel_max, inf when
                                           # agent.cap_idm_accel is off

    def of_vehicles(self, is_av):
        """These parameters with ``accel`` per vehicle slot: ``av_accel`` where ``is_av``, else ``accel``.

        Used only in a vehicle's own car-following terms (simulator.plan_speeds; docs/model.md)."""
        return self.replace(accel=jnp.where(is_av, av_accel(self.accel, self.av_accel_max), self.accel))


def av_accel_cap(cfg: Config) -> float:
    """What caps the AVs' own acceleration (``av_accel``): ``agent.accel_max`` with ``agent.cap_idm_accel``, else
    nothing (inf)."""
    return cfg.agent.accel_max if cfg.agent.cap_idm_accel else float("inf")


def av_accel(driver_accel, accel_max, xp=jnp):
    """The AVs' own maximum acceleration (IDM ``a``, SUMO vType ``accel``): ``min(driver.accel, accel_max)``,
    ``accel_max`` being ``av_accel_cap`` (agent.accel_max with agent.cap_idm_accel, else inf).

    One definition for both simulators: the fast one per slot (``DriverParams.of_vehicles``), the SUMO twin for
    the AV vType (``xp=numpy``, so that the float64 configured value is written unchanged)."""
    return xp.minimum(driver_accel, accel_max)


@struct.dataclass
class SimStepParams:
    step_length: jax.Array               # () s
    collision_min_gap_factor: jax.Array  # ()


@struct.dataclass
class MetricsParams:
    queue_speed: jax.Array       # m/s
    stop_speed: jax.Array        # m/s
    comfort_accel: jax.Array     # m/s^2
    acceptable_accel: jax.Array  # m/s^2


@struct.dataclass
class RewardParams:
    w_efficiency: jax.Array
    w_safety: jax.Array
    w_comfort: jax.Array
    w_queue: jax.Array
    w_deadlock: jax.Array
    w_lane_change: jax.Array
    ttc_threshold: jax.Array      # s
    lateral_threshold: jax.Array  # m
    comfort_accel: jax.Array      # m/s^2
    comfort_jerk: jax.Array       # m/s^3 (0: no jerk term)
    speed_min: jax.Array          # m/s
    lateral_min: jax.Array        # m
    collision_penalty: jax.Array  # () added unsquashed in a collision step


@struct.dataclass
class V2XParams:
    v2v_range: jax.Array    # m
    v2x_range: jax.Array    # m
    packet_loss: jax.Array  # probability


@struct.dataclass
class EnvParams:
    time_scale: jax.Array          # s, time to the MP is divided by this in observations
    min_speed_for_time: jax.Array  # m/s, speed floor of time to the MP


@struct.dataclass
class SimParams:
    road: RoadParams
    traffic: TrafficParams
    driver: DriverParams
    sim: SimStepParams
    metrics: MetricsParams
    reward: RewardParams
    v2x: V2XParams
    env: EnvParams


def make_params(cfg: Config) -> SimParams:
    """Float32 parameter pytree of ``cfg`` (the traced half of the configuration).

    The driver is ``cfg.driver`` with the fast simulator's ``cfg.surrogate`` scales applied (SUMO's vTypes
    take ``cfg.driver`` itself).
    """
    return SimParams(
        road=RoadParams(**_leafs_from(cfg.road, RoadParams, extra=dict(ramp_start=cfg.road.ramp_start))),
        traffic=TrafficParams(**_leafs_from(cfg.traffic, TrafficParams)),
        driver=DriverParams(**_leafs_from(cfg.surrogate.apply(cfg.driver), DriverParams,
                                          extra=dict(av_accel_max=av_accel_cap(cfg)))),
        sim=SimStepParams(**_leafs_from(cfg.sim, SimStepParams)),
        metrics=MetricsParams(**_leafs_from(cfg.metrics, MetricsParams)),
        reward=RewardParams(**_leafs_from(cfg.reward, RewardParams)),
        v2x=V2XParams(**_leafs_from(cfg.v2x, V2XParams)),
        env=EnvParams(**_leafs_from(cfg.env, EnvParams)),
    )


def _leafs_from(section, cls, extra: dict | None = None) -> dict:
    extra = extra or {}
    out = {}
    for f in dataclasses.fields(cls):
        value = extra[f.name] if f.name in extra else getattr(section, f.name)
        out[f.name] = jnp.asarray(float(value), dtype=jnp.float32)
    return out


# --------------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------------
@struct.dataclass
class VehicleState:
    """Fixed vehicle slots; a slot is meaningful only where ``active``."""

    active: jax.Array            # (N,) bool
    vehicle_id: jax.Array        # (N,) int32, unique within an environment, -1 when empty
    x: jax.Array                 # (N,) m, front bumper along the mainline axis
    v: jax.Array                 # (N,) m/s
    accel: jax.Array             # (N,) m/s^2, realised in the last step
    lane: jax.Array              # (N,) int32
    is_av: jax.Array             # (N,) bool
    from_ramp: jax.Array         # (N,) bool, entered on lane 0
    min_gap: jax.Array           # (N,) m, IDM s0 of this vehicle (the AV gap action sets it)
    speed_gain_left: jax.Array   # (N,) LC2013-like accumulated relative speed gain to the left
    speed_gain_right: jax.Array  # (N,) ... to the right
    keep_right: jax.Array        # (N,) accumulated keep-right desire
    merge_blocked: jax.Array     # (N,) bool, wanted to merge last step but no safe gap
    lookahead_speed: jax.Array   # (N,) m/s, LC2013's look-ahead speed (``dynamics/strategic.py``)
    lc_advice: jax.Array         # (N,) m/s, LC2013 speed advice for the next step (inf: none; ``strategic.py``)
    coop_blocked: jax.Array      # (N,) bool, a cooperative change left blocked by that lane's leader last step
                                 # (LC2013 ``_patchSpeed`` slows it next step; ``strategic.patch_speed``)
    stopped: jax.Array           # (N,) bool, a ramp vehicle that stopped on the acceleration lane
    lane_changes: jax.Array      # (N,) int32, lane changes so far
    depart_step: jax.Array       # (N,) int32, step of insertion


@struct.dataclass
class Counters:
    """Cumulative per-environment event counts (int32 scalars)."""

    inserted: jax.Array
    exited: jax.Array
    collided: jax.Array        # vehicles removed by a collision
    av_inserted: jax.Array
    av_collided: jax.Array
    ramp_inserted: jax.Array
    ramp_merged: jax.Array     # ramp vehicles that reached lane 1
    ramp_success: jax.Array    # ... without having stopped and without a collision in that step
    ramp_failed: jax.Array     # ramp vehicles that stopped on the acceleration lane, or collided before/in their merge
    lane_changes: jax.Array
    slot_starved: jax.Array    # lane-steps where a waiting vehicle fitted on the road but every slot was taken

    def add(self, *, inserted, exited, collided, is_av, from_ramp, merged, merge_success, ramp_failed, lane_change,
            slot_starved=0):
        """The counters after one step, from its per-slot event masks (JAX or NumPy arrays of (N,); ``lane_change``
        is the -1/0/+1 direction) and the step's count of slot-starved lanes (0 in the SUMO twin, which raises
        instead). One definition for the fast simulator and the SUMO twin."""
        return Counters(
            inserted=self.inserted + inserted.sum(),
            exited=self.exited + exited.sum(),
            collided=self.collided + collided.sum(),
            av_inserted=self.av_inserted + (inserted & is_av).sum(),
            av_collided=self.av_collided + (collided & is_av).sum(),
            ramp_inserted=self.ramp_inserted + (inserted & from_ramp).sum(),
            ramp_merged=self.ramp_merged + merged.sum(),
            ramp_success=self.ramp_success + merge_success.sum(),
            ramp_failed=self.ramp_failed + ramp_failed.sum(),
            lane_changes=self.lane_changes + (lane_change != 0).sum(),
            slot_starved=self.slot_starved + slot_starved,
        )


@struct.dataclass
class SimState:
    vehicles: VehicleState
    sorted_keys: jax.Array  # (N,) int32, packed (lane, x, slot) keys in ascending order (cache of vehicles)
    backlog: jax.Array      # (L,) int32, arrivals waiting for a safe insertion per lane
    step: jax.Array         # () int32
    next_id: jax.Array      # () int32
    counters: Counters


@struct.dataclass
class VehicleControl:
    """External control of vehicles (the AV hook). Where a mask is False, the HV models drive.

    ``speed`` is the next-step speed, applied exactly (SUMO speedMode 32 + setSpeed);
    ``lane_change`` is -1/0/+1 (right/none/left), carried out without safety checks
    (SUMO laneChangeMode 0 + changeLane); where ``lane_change_mask`` is set the vehicle makes no lane
    change of its own.
    """

    speed: jax.Array             # (N,) m/s
    speed_mask: jax.Array        # (N,) bool
    lane_change: jax.Array       # (N,) int32 in {-1, 0, 1}
    lane_change_mask: jax.Array  # (N,) bool

    @classmethod
    def none(cls, num_slots: int) -> "VehicleControl":
        z = jnp.zeros((num_slots,), jnp.float32)
        b = jnp.zeros((num_slots,), bool)
        return cls(speed=z, speed_mask=b, lane_change=jnp.zeros((num_slots,), jnp.int32), lane_change_mask=b)


@struct.dataclass
class StepEvents:
    """What happened in one step, per slot (before slots are reused)."""

    exited: jax.Array         # (N,) bool
    collided: jax.Array       # (N,) bool
    merged: jax.Array         # (N,) bool, ramp vehicle moved from lane 0 to lane 1
    merge_success: jax.Array  # (N,) bool
    lane_change: jax.Array    # (N,) int32 in {-1, 0, 1}
    inserted: jax.Array       # (N,) bool, slot filled this step
    arrivals: jax.Array       # (L,) int32 new arrivals this step
