"""Typed, frozen configuration for zmerge.

Every number the simulator uses lives here, with its unit and its allowed range. A config is loaded
from YAML (``configs/*.yaml``), optionally overridden from the command line
(``--set traffic.penetration_rate=0.4``) and validated; every error names the key and what is allowed.

Defaults are the paper's scenario as written down in docs/scenario.md (departures: docs/paper_departures.md).
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from zmerge_jax.methods import METHODS


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key and what is allowed."""


# --------------------------------------------------------------------------------------------------
# Range declarations: each field carries its allowed range in its metadata.
# --------------------------------------------------------------------------------------------------
def _f(default, lo=None, hi=None, *, lo_open=False, hi_open=False, doc=""):
    return field(default=default, metadata=dict(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, doc=doc))


@dataclass(frozen=True)
class RoadConfig:
    """Geometry of the merge segment (metres along the mainline axis x, m/s)."""

    length: float = _f(320.0, 0.0, lo_open=True, doc="x of the exit, m")
    warmup_end: float = _f(50.0, 0.0, doc="end of the warm-up zone = start of the pre-merging zone, m")
    merge_start: float = _f(200.0, 0.0, lo_open=True, doc="merging point (MP): ramp joins, acceleration lane starts, m")
    accel_lane_end: float = _f(300.0, 0.0, lo_open=True, doc="dead end of the acceleration lane (lane 0), m")
    ramp_length: float = _f(100.0, 0.0, lo_open=True, doc="on-ramp length before the MP, m")
    mainline_lanes: int = _f(2, 1, 6, doc="number of mainline lanes (lanes 1..N); lane 0 is ramp + acceleration lane")
    speed_limit: float = _f(32.0, 0.0, lo_open=True, doc="speed limit on every lane, m/s")

    @property
    def ramp_start(self) -> float:
        return self.merge_start - self.ramp_length

    @property
    def num_lanes(self) -> int:
        return self.mainline_lanes + 1

    def check(self, key: str) -> None:
        if not self.warmup_end < self.merge_start:
            raise ConfigError(f"{key}.warmup_end ({self.warmup_end}) must be < {key}.merge_start ({self.merge_start})")
        if not self.merge_start < self.accel_lane_end:
            raise ConfigError(
                f"{key}.accel_lane_end ({self.accel_lane_end}) must be > {key}.merge_start ({self.merge_start})")
        if not self.accel_lane_end < self.length:
            raise ConfigError(
                f"zones do not fit the road: {key}.accel_lane_end ({self.accel_lane_end}) must be < "
                f"{key}.length ({self.length})")
        if self.ramp_start < 0.0:
            raise ConfigError(
                f"zones do not fit the road: {key}.ramp_length ({self.ramp_length}) must be <= "
                f"{key}.merge_start ({self.merge_start}) so the ramp starts at x >= 0")


DEPART_SPEEDS = ("max", "desired")
DRIVER_MODELS = ("idm", "krauss")
NO_PASS_RIGHT = ("follow", "lc2013")


@dataclass(frozen=True)
class TrafficConfig:
    """Demand: Poisson arrivals per lane and the AV share."""

    mainline_flow: float = _f(3600.0, 0.0, 20000.0, doc="arrivals per mainline lane, veh/h")
    ramp_flow: float = _f(900.0, 0.0, 20000.0, doc="arrivals on the ramp, veh/h")
    penetration_rate: float = _f(0.6, 0.0, 1.0, doc="probability that an arriving vehicle is an AV")
    max_vehicles: int = _f(128, 8, 4096, doc="vehicle slots per environment (static)")
    depart_speed: str = field(default="max", metadata=dict(
        doc="insertion speed: max (the highest safe speed behind the lane's last vehicle, SUMO departSpeed=\"max\") "
            "| desired (only at the desired speed, and only once that is safe, SUMO departSpeed=\"desired\")"))

    def check(self, key: str) -> None:
        if self.depart_speed not in DEPART_SPEEDS:
            raise ConfigError(f"{key}.depart_speed = {self.depart_speed!r}; allowed: {', '.join(DEPART_SPEEDS)}")


@dataclass(frozen=True)
class DriverConfig:
    """Human driver: SUMO's IDM (MSCFModel_IDM) or Krauss (MSCFModel_Krauss) and an LC2013-like lane-change model."""

    model: str = field(default="idm", metadata=dict(
        doc="car-following model of human drivers: idm (SUMO's IDM) | krauss (SUMO's default Krauss, with dawdling "
            "driver.sigma); AVs that an agent does not drive follow it too"))

    accel: float = _f(2.6, 0.0, 20.0, lo_open=True, doc="IDM maximum acceleration a, m/s^2")
    decel: float = _f(4.5, 0.0, 20.0, lo_open=True, doc="IDM comfortable deceleration b, m/s^2")
    emergency_decel: float = _f(9.0, 0.0, 30.0, lo_open=True, doc="emergency-braking floor, m/s^2")
    tau: float = _f(1.0, 0.0, 10.0, lo_open=True, doc="IDM time headway T, s")
    min_gap: float = _f(2.5, 0.0, 50.0, doc="IDM jam distance s0 (SUMO minGap), m")
    delta: float = _f(4.0, 0.0, 20.0, lo_open=True, doc="IDM acceleration exponent")
    length: float = _f(5.0, 0.5, 30.0, doc="vehicle length, m")
    max_speed: float = _f(55.56, 0.0, 100.0, lo_open=True, doc="vType maxSpeed, m/s")
    speed_factor: float = _f(1.0, 0.1, 3.0, doc="desired speed = speed_factor x speed limit (speedDev 0)")
    lc_assertive: float = _f(1.0, 0.0, 100.0, lo_open=True, doc="LC2013 lcAssertive: secure gaps are divided by it")
    lc_speed_gain: float = _f(1.0, 0.0, 100.0, doc="LC2013 lcSpeedGain: eagerness to change for speed (0 = never)")
    lc_keep_right: float = _f(1.0, 0.0, 100.0, doc="LC2013 lcKeepRight: eagerness to return right (0 = never)")
    lc_cooperative: float = _f(1.0, 0.0, 1.0, doc="LC2013 lcCooperative: willingness to change lanes to let a merger "
                               "in, and the default of lc_cooperative_speed (0 = never)")
    lc_cooperative_margin: float = _f(0.0, 0.0, 50.0, doc="extra room a follower braking for a merger leaves behind "
                                      "it, m (0 = SUMO)")
    lc_cooperative_speed: float = _f(-1.0, -1.0, 1.0, doc="LC2013 lcCooperativeSpeed: how fully a vehicle follows lane-"
                                     "change speed advice (-1 = lc_cooperative, SUMO's default)")
    lc_strategic: float = _f(1.0, -1.0, 100.0, doc="LC2013 lcStrategic: scales the look-ahead distance of the "
                             "strategic change off the acceleration lane (< 0 = never urgent)")
    lc_lookahead_left: float = _f(2.0, 0.0, 100.0, lo_open=True, doc="LC2013 lcLookaheadLeft: factor of the "
                                  "look-ahead distance for changes to the left")
    speed_gain_threshold: float = _f(0.2, 0.0, 100.0, lo_open=True, doc="accumulated relative gain that triggers a change")
    keep_right_time: float = _f(5.0, 0.0, 100.0, lo_open=True, doc="seconds of a free right lane before returning right")
    keep_right_acceptance_time: float = _f(7.0, 0.0, 100.0, lo_open=True, doc="LC2013's legacy keep-right acceptance: "
                                           "the acceptance time is this x (v0 / speed limit) x max(1, v) s (SUMO's 7)")
    overtake_right: bool = _f(False, doc="allow passing slower left-lane leaders on the right")
    congested_speed: float = _f(16.6667, 0.0, 100.0, doc="below this speed (60 km/h) passing on the right is allowed (SUMO), m/s")
    no_pass_right: str = field(default="lc2013", metadata=dict(
        doc="form of the no-overtaking-on-the-right rule (static): follow (brake behind a slower left-lane leader "
            "at a safe gap, up to decel, in the speed planning) | lc2013 (SUMO's MSLCM_LC2013 form as next-step "
            "speed advice: never below that leader's speed unless the vehicle already wants to change left for "
            "speed, else that speed less 10 km/h where following it needs more than decel; only where faster than "
            "it or on a faster lane; with a speed-gain impulse to change left; docs/model.md step 4)"))
    sigma: float = _f(0.5, 0.0, 1.0, doc="Krauss dawdling (SUMO sigma): each step the speed drops by up to sigma x "
                      "accel x dt at random (driver.model=krauss only; SUMO's default 0.5)")

    def check(self, key: str) -> None:
        if self.model not in DRIVER_MODELS:
            raise ConfigError(f"{key}.model = {self.model!r}; allowed: {', '.join(DRIVER_MODELS)}")
        if self.no_pass_right not in NO_PASS_RIGHT:
            raise ConfigError(f"{key}.no_pass_right = {self.no_pass_right!r}; allowed: {', '.join(NO_PASS_RIGHT)}")


@dataclass(frozen=True)
class SimConfig:
    """Time stepping and collision rules."""

    step_length: float = _f(0.1, 0.0, 1.0, lo_open=True, doc="simulation step dt, s")
    collision_min_gap_factor: float = _f(0.0, 0.0, 1.0, doc="collision when gap < factor x minGap (0 = physical overlap)")
    view_slots: int = _f(48, 0, 4096, doc="slots of the compacted views that batches of environments are stepped "
                         "on where they have room (0 or >= traffic.max_vehicles: off; same results, docs/model.md)")
    small_view_slots: int = _f(32, 0, 4096, doc="a smaller view tried first: a step where enough roads fit it "
                               "steps on it (0: off; must be below sim.view_slots)")
    view_min_envs: int = _f(64, 1, 2**31 - 1, doc="batches of fewer environments step all slots")
    view_large_share: float = _f(0.125, 0.0, 1.0, lo_open=True, doc="share of a batch stepped on all slots")
    block_envs: int = _f(256, 0, 2**31 - 1, doc="chunked rollouts run larger batches (per device) block by block "
                         "of this many environments, for the cache (0 = all at once; same results)")


@dataclass(frozen=True)
class MetricsConfig:
    """Thresholds of the metrics (docs/metrics.md)."""

    queue_speed: float = _f(2.0, 0.0, 50.0, lo_open=True, doc="a vehicle below this speed is queued, m/s")
    stop_speed: float = _f(0.1, 0.0, 50.0, lo_open=True, doc="a ramp vehicle below this on the acceleration lane has stopped, m/s")
    comfort_accel: float = _f(1.47, 0.0, 20.0, lo_open=True, doc="comfortable |a| threshold, m/s^2")
    acceptable_accel: float = _f(2.12, 0.0, 20.0, lo_open=True, doc="acceptable |a| threshold, m/s^2")


@dataclass(frozen=True)
class V2XConfig:
    """RSU / V2V communication (used by the observation, next issue)."""

    v2v_range: float = _f(100.0, 0.0, 10000.0, lo_open=True, doc="V2V range, m")
    v2x_range: float = _f(500.0, 0.0, 100000.0, lo_open=True, doc="RSU range, m")
    rsu_period_steps: int = _f(1, 1, 10000, doc="RSU update period, steps")
    latency_steps: int = _f(0, 0, 1000, doc="message latency, steps")
    packet_loss: float = _f(0.0, 0.0, 1.0, doc="probability that an RSU update is lost")


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the paper's six reward terms (each squashed by tanh)."""

    w_efficiency: float = _f(1.0, 0.0, 100.0)
    w_safety: float = _f(1.0, 0.0, 100.0)
    w_comfort: float = _f(0.2, 0.0, 100.0)
    w_queue: float = _f(0.5, 0.0, 100.0)
    w_deadlock: float = _f(0.5, 0.0, 100.0)
    w_lane_change: float = _f(0.1, 0.0, 100.0)
    ttc_threshold: float = _f(1.2, 0.0, 100.0, lo_open=True, doc="TTC below this is penalised, s")
    lateral_threshold: float = _f(12.0, 0.0, 1000.0, lo_open=True, doc="gap to the target-lane leader/follower below this is penalised, m")
    comfort_accel: float = _f(2.6, 0.0, 30.0, lo_open=True, doc="|a| above this is penalised, m/s^2")
    comfort_jerk: float = _f(0.0, 0.0, 1000.0, doc="|jerk| above this is penalised in the comfort term as |a| "
                                                   "above comfort_accel is, m/s^3 (0 = off, the paper's term)")
    speed_min: float = _f(0.0, 0.0, 100.0, doc="lower speed bound of the efficiency terms (upper: road.speed_limit), m/s")
    lateral_min: float = _f(0.5, 0.0, 100.0, lo_open=True, doc="floor of the lateral distance in -threshold/D, m")
    collision_penalty: float = _f(0.0, 0.0, 1e6, doc="extra, unsquashed penalty in the step an agent collides "
                                                      "(0 = the paper's reward; see docs/training.md)")


@dataclass(frozen=True)
class EnvConfig:
    """The multi-agent environment: which method's action/observation masks, episode length, scales."""

    method: str = field(default="zmerge", metadata=dict(doc=" | ".join(METHODS)))
    episode_steps: int = _f(3000, 1, 10_000_000, doc="steps before truncation and auto-reset")
    time_scale: float = _f(10.0, 0.0, 1000.0, lo_open=True, doc="time to the MP is divided by this (then clipped to [-1, 1]), s")
    min_speed_for_time: float = _f(1.0, 0.0, 100.0, lo_open=True, doc="speed floor of time to the MP, m/s")

    def check(self, key: str) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"{key}.method = {self.method!r} is not a method; allowed: {', '.join(METHODS)}")


@dataclass(frozen=True)
class AgentConfig:
    """P-DQN networks and the hybrid action's parameter ranges."""

    hidden: tuple = _f((256, 512, 512, 128), doc="hidden layer sizes")
    accel_min: float = _f(-4.5, -30.0, 0.0)
    accel_max: float = _f(2.6, 0.0, 30.0)
    gap_min: float = _f(5.0, 0.0, 100.0)
    gap_max: float = _f(20.0, 0.0, 100.0)
    multi_pass: bool = _f(False, doc="MP-DQN Q-network")
    shield: bool = _f(False, doc="safety shield: lane changes and accelerations kept collision-free under "
                                 "emergency braking (zmerge_jax/actions.py); off = the paper's profiler")
    cap_idm_accel: bool = _f(False, doc="the AVs' own car-following maximum acceleration (IDM a, SUMO's AV vType "
                                        "accel) is min(driver.accel, accel_max), not driver.accel: keep, gap and "
                                        "lane changes then stay within accelerate's range (types.av_accel; "
                                        "docs/model.md; docs/results.md, ablation)")
    jerk_limit: float = _f(0.0, 0.0, 100.0, doc="m/s^3, 0 = off: accelerate(a) never raises a positive acceleration "
                                                "faster than this, and eases off towards the speed limit (at most "
                                                "sqrt(2 jerk_limit (limit - v))); braking is never limited "
                                                "(actions.decode; docs/results.md, ablation)")
    mask_infeasible: bool = _f(False, doc="the greedy choice, the exploring choice and the Double target's argmax "
                                          "skip the lane changes the action profiler would refuse, read from the "
                                          "same observation (actions.feasible_kinds; docs/results.md, ablation)")

    def check(self, key: str) -> None:
        if not self.gap_min < self.gap_max:
            raise ConfigError(f"{key}.gap_min ({self.gap_min}) must be < {key}.gap_max ({self.gap_max})")
        if any((not isinstance(h, int)) or isinstance(h, bool) or h < 1 for h in self.hidden):
            raise ConfigError(f"{key}.hidden must be a list of positive integers, got {list(self.hidden)}")


@dataclass(frozen=True)
class TrainConfig:
    """Multi-agent Double P-DQN training (the paper's table; rescaled in ``configs/fast.yaml``).

    A *step* is one vectorised environment step: all ``num_envs`` environments advance by one dt and every
    active agent adds one transition to the shared buffer. Schedules (epsilon, evaluation, checkpoints)
    count steps; the target update counts gradient steps.
    """

    num_envs: int = _f(1, 1, 1_000_000, doc="parallel training environments")
    total_steps: int = _f(1_000_000, 1, 10**12, doc="vectorised environment steps of the whole run")
    chunk_steps: int = _f(100, 1, 1_000_000, doc="steps per compiled chunk (progress, logs, checkpoints)")
    batch_size: int = _f(64, 1, 1_000_000, doc="transitions per gradient step")
    buffer_size: int = _f(100_000, 1, 100_000_000, doc="replay buffer capacity, transitions")
    max_agent_share: float = _f(0.3, 0.0, 1.0, lo_open=True,
                                doc="the networks act for at most this share of all slots per step (packed); "
                                    "agents beyond it keep")
    learning_starts: int = _f(1_000, 0, 100_000_000, doc="transitions in the buffer before the first gradient step")
    updates_per_step: int = _f(1, 0, 1_000, doc="gradient steps after each environment step")
    update_before_add: bool = _f(False, doc="a step's gradient steps learn from batches drawn at the end of the "
                                            "last step, before that step's transitions were added (then they do "
                                            "not wait for the environment step; docs/training.md)")
    gamma: float = _f(0.995, 0.0, 1.0)
    lr_actor: float = _f(1e-4, 0.0, 1.0, lo_open=True, doc="Adam learning rate of the parameter actor")
    lr_q: float = _f(1e-4, 0.0, 1.0, lo_open=True, doc="Adam learning rate of the Q-network")
    grad_clip: float = _f(10.0, 0.0, 1e6, lo_open=True, doc="global gradient-norm clip of both nets")
    huber_delta: float = _f(1.0, 0.0, 1e6, lo_open=True, doc="Huber loss threshold")
    target_update: int = _f(35_000, 1, 10**12, doc="gradient steps between hard target updates")
    epsilon_start: float = _f(1.0, 0.0, 1.0)
    epsilon_end: float = _f(0.01, 0.0, 1.0)
    epsilon_decay: float = _f(0.999985, 0.0, 1.0, doc="epsilon = max(end, start * decay^step)")
    param_noise: float = _f(0.1, 0.0, 10.0, doc="std of Gaussian noise on the actor's parameters (in [-1, 1] units)")
    eval_every: int = _f(10_000, 1, 10**12, doc="steps between greedy evaluations")
    eval_envs: int = _f(16, 1, 1_000_000, doc="environments per evaluation")
    eval_steps: int = _f(1_000, 1, 10_000_000, doc="steps per evaluation (from an empty road)")
    eval_seed: int = _f(1_000_003, 0, 2**31 - 1, doc="PRNG seed of the evaluation roads, never used in training")
    eval_penetration_rate: float = _f(0.6, 0.0, 1.0, doc="penetration rate of the evaluation roads")
    checkpoint_every: int = _f(10_000, 1, 10**12, doc="steps between checkpoints")

    def check(self, key: str) -> None:
        if self.epsilon_end > self.epsilon_start:
            raise ConfigError(f"{key}.epsilon_end ({self.epsilon_end}) must be <= {key}.epsilon_start "
                              f"({self.epsilon_start})")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"{key}.batch_size ({self.batch_size}) must be <= {key}.buffer_size ({self.buffer_size})")


@dataclass(frozen=True)
class RandomizeConfig:
    """Domain randomisation for training: each training environment draws its own parameters per episode.

    Every parameter named in ``driver_params`` is multiplied by U(1 - driver_spread, 1 + driver_spread), the
    two demand flows by U(1 - demand_spread, 1 + demand_spread), and with ``penetration_rates = [lo, hi]``
    the penetration rate is drawn from U(lo, hi); evaluation always uses the nominal values.
    """

    enabled: bool = _f(False, doc="draw the parameters below per training environment and episode")
    driver_params: tuple = _f(("accel", "decel", "tau", "min_gap", "lc_assertive", "speed_factor"),
                              doc="driver.* parameters to randomise")
    driver_spread: float = _f(0.1, 0.0, 0.9, doc="relative half-width of the driver draws")
    demand_spread: float = _f(0.0, 0.0, 0.9, doc="relative half-width of the mainline and ramp flow draws")
    penetration_rates: tuple = _f((), doc="[lo, hi]: draw the penetration rate from U(lo, hi) (empty: traffic's)")

    def check(self, key: str) -> None:
        _check_driver_names(self.driver_params, f"{key}.driver_params")
        r = self.penetration_rates
        if r and not (len(r) == 2 and all(isinstance(v, (int, float)) for v in r) and 0.0 <= r[0] <= r[1] <= 1.0):
            raise ConfigError(f"{key}.penetration_rates must be empty or [lo, hi] with 0 <= lo <= hi <= 1, got {list(r)}")


def _driver_float_params() -> list:
    return [f.name for f in dataclasses.fields(DriverConfig) if f.type in ("float", float)]


@dataclass(frozen=True)
class SurrogateConfig:
    """The fast simulator's own corrections to the human-driver model, fitted to SUMO (``zmerge calibrate``).

    SUMO's vTypes always take ``driver.*``; the fast simulator uses ``driver.<p> x scales[i]`` for each
    ``p = params[i]``. Empty (the default): the fast simulator drives with ``driver.*`` unchanged.
    ``configs/calibrated.yaml`` holds fitted values (docs/sim2sim.md).
    """

    params: tuple = _f((), doc="driver.* parameters the fast simulator scales")
    scales: tuple = _f((), doc="one factor > 0 per entry of params")

    def check(self, key: str) -> None:
        _check_driver_names(self.params, f"{key}.params")
        if len(self.scales) != len(self.params):
            raise ConfigError(f"{key}.scales needs one factor per entry of {key}.params: got {len(self.scales)} "
                              f"for {len(self.params)}")
        for i, s in enumerate(self.scales):
            if isinstance(s, bool) or not isinstance(s, (int, float)) or not (math.isfinite(s) and s > 0):
                raise ConfigError(f"{key}.scales[{i}] = {s!r} must be a number > 0")

    def apply(self, driver: "DriverConfig") -> "DriverConfig":
        """``driver`` as the fast simulator uses it."""
        return dataclasses.replace(driver, **{p: getattr(driver, p) * float(s) for p, s in zip(self.params, self.scales)})


def _check_driver_names(names: tuple, key: str) -> None:
    allowed = _driver_float_params()
    unknown = [p for p in names if p not in allowed]
    if unknown:
        raise ConfigError(f"{key}: {', '.join(map(repr, unknown))} is not a driver parameter; allowed: "
                          f"{', '.join(allowed)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"{key} names a parameter twice: {list(names)}")


@dataclass(frozen=True)
class CalibrateConfig:
    """``zmerge calibrate``: fit ``surrogate`` to SUMO on human-driven traffic (docs/sim2sim.md).

    SUMO runs ``fit_seeds`` at each demand level of ``fit_demands`` (a factor on both flows); the fast
    simulator runs ``population`` scale vectors at once (vmap over parameters), ``envs`` roads each, and a
    cross-entropy search in log-scale keeps the ``elites`` best for ``iterations`` rounds. The loss is the
    mean of ((fast - SUMO) / tolerance)^2 over ``metrics`` and demand levels. The fit is then checked on
    ``validate_seeds`` at ``fit_demands`` and ``validate_demands``, which it never saw.
    """

    params: tuple = _f(("lc_assertive", "lc_cooperative", "lc_speed_gain"),
                       doc="driver.* parameters to fit (as surrogate scales: those that act here, docs/sim2sim.md 4)")
    scale_min: float = _f(0.1, 0.0, 1.0, lo_open=True, doc="smallest scale searched")
    scale_max: float = _f(10.0, 1.0, 1000.0, doc="largest scale searched (and driver.* ranges)")
    fit_demands: tuple = _f((0.3, 1.0), doc="demand factors (x traffic flows) used for fitting")
    validate_demands: tuple = _f((0.5, 1.25), doc="demand factors only used to check the fit")
    fit_seeds: tuple = _f((1, 2, 3, 4, 5), doc="SUMO seeds used for fitting")
    validate_seeds: tuple = _f((11, 12, 13, 14, 15), doc="SUMO seeds only used to check the fit")
    penetration_rate: float = _f(0.0, 0.0, 1.0, doc="AV share of the calibration traffic (AVs drive as HVs)")
    duration: float = _f(300.0, 1.0, 7200.0, doc="simulated seconds per run, from an empty road")
    envs: int = _f(24, 1, 4096, doc="fast-simulator roads per demand level and candidate")
    population: int = _f(32, 2, 4096, doc="candidates per search round")
    elites: int = _f(6, 1, 4096, doc="best candidates kept per round")
    iterations: int = _f(5, 1, 100, doc="search rounds")
    init_spread: float = _f(0.5, 0.0, 10.0, lo_open=True, doc="std of the first round's log-scales")
    metrics: tuple = _f(("average_speed_mps", "outflow_veh_per_h", "queue_accel_lane_mean", "queue_premerge_mean",
                         "queue_ramp_mean", "ramp_success_rate_pct", "merge_x_mean_m", "lane_changes_per_veh"),
                        doc="summary figures compared")
    tolerances: tuple = _f((0.5, 150.0, 0.5, 0.5, 0.5, 10.0, 5.0, 0.05),
                           doc="one scale per metric: a gap of this size costs 1")
    seed: int = _f(0, 0, 2**31 - 1, doc="PRNG seed of the search and of the fast simulator's roads")

    def check(self, key: str) -> None:
        _check_driver_names(self.params, f"{key}.params")
        if not self.params:
            raise ConfigError(f"{key}.params must name at least one driver parameter")
        if self.elites > self.population:
            raise ConfigError(f"{key}.elites ({self.elites}) must be <= {key}.population ({self.population})")
        if len(self.tolerances) != len(self.metrics):
            raise ConfigError(f"{key}.tolerances needs one entry per metric: got {len(self.tolerances)} for "
                              f"{len(self.metrics)}")
        for name in ("fit_demands", "validate_demands", "tolerances"):
            for i, v in enumerate(getattr(self, name)):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                    raise ConfigError(f"{key}.{name}[{i}] = {v!r} must be a number > 0")
        if not self.fit_demands:
            raise ConfigError(f"{key}.fit_demands must hold at least one demand factor")
        for name in ("fit_seeds", "validate_seeds"):
            seeds = getattr(self, name)
            if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
                raise ConfigError(f"{key}.{name} must be a non-empty list of integers >= 0, got {list(seeds)}")
        if set(self.fit_seeds) & set(self.validate_seeds):
            raise ConfigError(f"{key}.validate_seeds must differ from {key}.fit_seeds: "
                              f"{sorted(set(self.fit_seeds) & set(self.validate_seeds))} in both")


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``configs/default.yaml`` is the paper's scenario."""

    seed: int = _f(0, 0, 2**31 - 1)
    road: RoadConfig = field(default_factory=RoadConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    v2x: V2XConfig = field(default_factory=V2XConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    randomize: RandomizeConfig = field(default_factory=RandomizeConfig)
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)

    def check(self, key: str) -> None:
        d = self.driver
        if d.length + d.min_gap >= self.road.length:
            raise ConfigError("driver.length + driver.min_gap must be shorter than road.length")
        t = self.train
        per_step = t.num_envs * self.traffic.max_vehicles
        if t.buffer_size < per_step:
            raise ConfigError(f"train.buffer_size ({t.buffer_size}) must hold one step of every slot: at least "
                              f"train.num_envs x traffic.max_vehicles = {per_step}")
        validate(self.surrogate.apply(d), "driver (x surrogate.scales)")
        self._check_randomize_draws()
        views = self.sim.view_slots
        if views and views <= self.road.num_lanes:
            raise ConfigError(f"sim.view_slots ({views}) must be 0 (off) or more than the {self.road.num_lanes} "
                              "lanes (a view keeps a free slot per lane); from traffic.max_vehicles up it is off")
        small = self.sim.small_view_slots
        if small and views and not self.road.num_lanes < small < views:
            raise ConfigError(f"sim.small_view_slots ({small}) must be 0 (off) or more than the {self.road.num_lanes} "
                              f"lanes and less than sim.view_slots ({views})")
        if t.eval_seed == self.seed:
            raise ConfigError(f"train.eval_seed must differ from seed ({self.seed}): evaluation roads are never "
                              "used in training")

    def _check_randomize_draws(self) -> None:
        """Domain randomisation never draws outside the validated ranges: the extremes of every draw (the fast
        simulator's driver x (1 -/+ randomize.driver_spread), the flows x (1 -/+ randomize.demand_spread)) must
        pass the same range checks as a configured value."""
        r = self.randomize
        if not r.enabled:
            return

        def scaled(section, names, factor):  # to 12 digits: 1 - 0.9 is 0.09999999999999998 in floating point
            return dataclasses.replace(section, **{n: float(f"{getattr(section, n) * factor:.12g}") for n in names})

        driver = self.surrogate.apply(self.driver)
        for sign in (-1.0, 1.0):
            for section, names, spread, key in ((driver, r.driver_params, r.driver_spread, "randomize.driver_spread"),
                                                (self.traffic, ("mainline_flow", "ramp_flow"), r.demand_spread,
                                                 "randomize.demand_spread")):
                try:
                    validate(scaled(section, names, 1.0 + sign * spread), "driver" if section is driver else "traffic")
                except ConfigError as err:
                    raise ConfigError(f"domain randomisation would draw outside the allowed range at x "
                                      f"{1.0 + sign * spread:g} ({key} = {spread:g}): {err}; narrow the spread or "
                                      f"leave the parameter out of randomize.driver_params") from None


# --------------------------------------------------------------------------------------------------
# Building and validation
# --------------------------------------------------------------------------------------------------
def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _type_name(tp) -> str:
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string", tuple: "a list"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _coerce(value: Any, tp, key: str):
    """Check ``value`` against the annotated type ``tp``; ints are accepted where floats are."""
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(float(value)):
                raise ConfigError(f"{key} must be a finite number, got {value!r}")
            return float(value)
    elif tp is tuple:
        if isinstance(value, (list, tuple)):
            return tuple(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    raise ConfigError(f"{key} must be {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def _check_range(value, meta: Mapping, key: str) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is None and hi is None or isinstance(value, (bool, tuple)):
        return
    lo_ok = lo is None or (value > lo if meta.get("lo_open") else value >= lo)
    hi_ok = hi is None or (value < hi if meta.get("hi_open") else value <= hi)
    if not (lo_ok and hi_ok):
        left = "(" if meta.get("lo_open") else "["
        right = ")" if meta.get("hi_open") else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ConfigError(f"{key} = {value!r} is out of range: allowed {left}{lo_s}, {hi_s}{right}")


# settings that no longer exist, with why: a configuration written before (a run folder's config.yaml, a shipped
# policy's) still loads, without them
RETIRED_KEYS = {
    "driver.speed_gain_lookahead": "LC2013's anticipated lane speeds have no horizon (docs/sim2sim.md 6.13)",
}


def from_dict(cls, data: Mapping | None, key: str = ""):
    """Build dataclass ``cls`` from a (nested) mapping, rejecting unknown keys and wrong types (``RETIRED_KEYS``
    are dropped)."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{key or 'config'} must be a mapping of settings, got {type(data).__name__}")
    data = {k: v for k, v in data.items() if _join(key, k) not in RETIRED_KEYS}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"in '{key}'" if key else "at the top level"
        raise ConfigError(f"unknown key {', '.join(repr(_join(key, u)) for u in unknown)} {where}; "
                          f"allowed: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        sub = _join(key, name)
        tp = hints[name]
        if name not in data:
            continue
        if _is_dataclass_type(tp):
            kwargs[name] = from_dict(tp, data[name], sub)
        else:
            kwargs[name] = _coerce(data[name], tp, sub)
    obj = cls(**kwargs)
    validate(obj, key)
    return obj


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def validate(obj, key: str = "") -> None:
    """Range-check every field of ``obj`` (recursively) and run its cross-field ``check``."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        sub = _join(key, f.name)
        if _is_dataclass_type(hints[f.name]):
            validate(value, sub)
        else:
            _coerce(value, hints[f.name], sub)
            _check_range(value, f.metadata, sub)
    if hasattr(obj, "check"):
        obj.check(key)


def to_dict(obj) -> dict:
    """Plain nested dict (tuples as lists) suitable for YAML/JSON."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """``'traffic.penetration_rate=0.4'`` -> (['traffic', 'penetration_rate'], 0.4) (value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    path, raw = text.split("=", 1)
    path = path.strip()
    if not path or any(not p for p in path.split(".")):
        raise ConfigError(f"override {text!r} must look like section.key=value")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: cannot parse value {raw!r}: {err}") from None
    return path.split("."), value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    data = _deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        if ".".join(path) in RETIRED_KEYS:
            raise ConfigError(f"override {text!r}: {'.'.join(path)} is no longer a setting: "
                              f"{RETIRED_KEYS['.'.join(path)]}")
        node = data
        for p in path[:-1]:
            child = node.get(p)
            if child is None:
                child = node[p] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {p!r} is a setting, not a section")
            node = child
        node[path[-1]] = value
    return data


def _deepcopy(d):
    return {k: _deepcopy(v) if isinstance(v, dict) else v for k, v in d.items()}


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load ``path`` (YAML), apply ``section.key=value`` overrides, validate and return a frozen Config."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"config file {p} is not valid YAML: {err}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping of sections, got {type(data).__name__}")
    data = apply_overrides(data, overrides)
    return from_dict(Config, data)


def replace(cfg: Config, **sections) -> Config:
    """``replace(cfg, traffic=dict(penetration_rate=0.0))``: a validated copy with some settings changed."""
    data = to_dict(cfg)
    for name, values in sections.items():
        if isinstance(values, Mapping):
            data.setdefault(name, {}).update(values)
        else:
            data[name] = values
    return from_dict(Config, data)
