"""Sim-to-sim parity probes: the same scenario in zmerge_jax and in SUMO, side by side.

    python -m sumo_validate.parity platoon [--set driver.model=krauss --set driver.sigma=0] [--json]
    python -m sumo_validate.parity dawdling [--seeds 30] [--json]        # Krauss at its sigma (default 0.5)
    python -m sumo_validate.parity insertion [--set traffic.depart_speed=desired] [--seeds 1] [--duration 60]
    python -m sumo_validate.parity traffic [--seeds 3] [--duration 300] [--envs 8] [--json]
    python -m sumo_validate.parity scenes [--only NAME ...] [--set key=value] [--json]

``platoon``: one mainline lane, a scripted leader (speed profile applied exactly in both: SUMO speedMode 32
+ setSpeed, zmerge ``VehicleControl``) and IDM followers from the same initial state; the trajectories of
both simulators, their largest position and speed differences per vehicle. Both run the same IDM (or
Krauss, ``driver.model``) equations (docs/sumo_reference.md), so what remains is floating point: zmerge computes in float32 (a position near
x = 1 km is resolved to 6e-5 m, a speed near 25 m/s to 2e-6 m/s), SUMO in float64.

``dawdling``: the platoon with Krauss drivers at ``driver.sigma`` (default 0.5) over seeds, compared in
distribution (``platoon_dawdling``). ``insertion``: every insertion and hold of the config's traffic in SUMO
against the fast simulator's insertion rule on the same tail, and the inserted speeds, gaps and inflow of
both (``insertion``).

``scenes``: the scripted merge scenes of ``sumo_validate.scenes`` (one merger, a lane-1 stream) in both.

``traffic``: human-driven traffic (PR 0) at the config's demand: SUMO seeds through the twin
(``sumo_validate.evaluate``) beside zmerge environments (``zmerge_jax.rollout``), the same metric definitions.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate.settings import SumoSettings

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
PLATOON_ROAD = dict(length=2000.0, warmup_end=50.0, merge_start=1800.0, accel_lane_end=1900.0, ramp_length=100.0,
                    mainline_lanes=1)
PLATOON_LEADER_X = 300.0     # m, front bumper of the leader at t = 0
PLATOON_GAP = 40.0           # m, initial bumper gaps
PLATOON_SPEED = 25.0         # m/s, initial speed of every vehicle
PLATOON_FOLLOWERS = 4
PLATOON_AV_FOLLOWERS = (1, 3)  # ``platoon(av_followers=True)``: these followers are AVs (vType "av", is_av)
PER_RUN_TOTALS = ("vehicle_steps", "collisions", "ramp_resolved", "ramp_inserted")
TRAFFIC_METRICS = (
    ("average_speed_mps", "mean speed, m/s", "{:.2f}"),
    ("mean_vehicles_on_road", "vehicles on the segment", "{:.1f}"),
    ("inflow_veh_per_h", "inflow (inserted), veh/h", "{:.0f}"),
    ("outflow_veh_per_h", "outflow, veh/h", "{:.0f}"),
    ("backlog_final_mean", "insertion backlog at the end, veh", "{:.0f}"),
    ("queue_accel_lane_mean", "queue, acceleration lane, veh", "{:.2f}"),
    ("queue_premerge_mean", "queue, pre-merging mainline, veh", "{:.2f}"),
    ("queue_ramp_mean", "queue, on-ramp, veh", "{:.2f}"),
    ("ramp_success_rate_pct", "ramp success rate, %", "{:.1f}"),
    ("ramp_inserted", "ramp vehicles inserted per run", "{:.1f}"),
    ("ramp_resolved", "ramp vehicles resolved per run", "{:.1f}"),
    ("mean_abs_accel_mps2", "|a| mean, m/s^2", "{:.2f}"),
    ("share_above_comfort_pct", "|a| > 1.47 m/s^2, %", "{:.1f}"),
    ("lane_changes_per_veh", "lane changes per vehicle", "{:.3f}"),
)


def leader_profile(num_steps: int, dt: float, reaccel: float = 1.5) -> np.ndarray:
    """(T,) leader speeds: 25 m/s for 5 s, -3 m/s^2 to 10 m/s, 10 m/s for 5 s, +``reaccel`` m/s^2 back to
    25 m/s (a ``reaccel`` above the followers' IDM ``a`` opens their gaps: they accelerate at nearly ``a``)."""
    t = np.arange(1, num_steps + 1) * dt
    v = np.full(num_steps, PLATOON_SPEED)
    v = np.where(t > 5.0, np.maximum(PLATOON_SPEED - 3.0 * (t - 5.0), 10.0), v)
    return np.where(t > 15.0, np.minimum(10.0 + reaccel * (t - 15.0), PLATOON_SPEED), v)


def platoon_config(cfg: Config) -> Config:
    return replace(cfg, road=PLATOON_ROAD, traffic=dict(mainline_flow=0.0, ramp_flow=0.0, max_vehicles=8))


def platoon_initial(cfg: Config):
    """(x (K,), v (K,)) of the leader and its followers, leader first."""
    spacing = PLATOON_GAP + cfg.driver.length
    x = PLATOON_LEADER_X - spacing * np.arange(PLATOON_FOLLOWERS + 1)
    return x, np.full(x.shape, PLATOON_SPEED)


def platoon_is_av(av_followers: bool) -> np.ndarray:
    """(K,) bool: which platoon vehicles are AVs (none, or ``PLATOON_AV_FOLLOWERS``); the leader never is."""
    is_av = np.zeros(PLATOON_FOLLOWERS + 1, bool)
    if av_followers:
        is_av[list(PLATOON_AV_FOLLOWERS)] = True
    return is_av


def platoon_zmerge(cfg: Config, profile: np.ndarray, seeds=(0,), av_followers: bool = False):
    """(x (T, K), v (T, K)) from zmerge_jax's simulator; with several ``seeds`` (the PRNG of Krauss's dawdling),
    (S, T, K) arrays, one run per seed (vmapped). ``av_followers``: ``platoon_is_av``."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.simulator import Simulator
    from zmerge_jax.types import VehicleControl

    sim, params = Simulator.from_config(cfg)
    x0, v0 = platoon_initial(cfg)
    k = x0.shape[0]
    state = sim.state_from_arrays(params, x0, v0, np.ones(k, np.int32), is_av=platoon_is_av(av_followers))
    mask = jnp.zeros(sim.num_slots, bool).at[0].set(True)

    def body(s, inputs):
        key, speed = inputs
        control = VehicleControl.none(sim.num_slots).replace(speed=jnp.zeros(sim.num_slots).at[0].set(speed),
                                                             speed_mask=mask)
        s, _ = sim.step(key, s, params, control)
        return s, (s.vehicles.x[:k], s.vehicles.v[:k])

    def run(seed, speeds):
        keys = jax.random.split(jax.random.PRNGKey(seed), speeds.shape[0])
        return jax.lax.scan(body, state, (keys, speeds))[1]

    x, v = jax.jit(jax.vmap(run, in_axes=(0, None)))(jnp.asarray(seeds, jnp.uint32), jnp.asarray(profile, jnp.float32))
    x, v = np.asarray(x, np.float64), np.asarray(v, np.float64)
    return (x[0], v[0]) if len(seeds) == 1 else (x, v)


def platoon_sumo(cfg: Config, profile: np.ndarray, settings: SumoSettings = SumoSettings(), seed: int = 0,
                 av_followers: bool = False):
    """(x (T, K), v (T, K)) from SUMO on the network built from ``cfg``, run with ``--seed seed``; the AVs of
    ``platoon_is_av`` take the AV vType (not driven by an agent: its car-following model drives them)."""
    from sumo_validate.network import AV_TYPE, HV_TYPE, MAIN, build_scenario
    from sumo_validate.settings import import_sumo

    ts, _ = import_sumo()
    scenario = build_scenario(cfg, settings, duration=len(profile) * cfg.sim.step_length + 1.0)
    x0, v0 = platoon_initial(cfg)
    ids = [f"p{i}" for i in range(len(x0))]
    ts.start(scenario.sumo_args(seed=seed))
    try:
        for vid, x, v, av in zip(ids, x0, v0, platoon_is_av(av_followers)):
            ts.vehicle.add(vid, f"r_{MAIN}", typeID=AV_TYPE if av else HV_TYPE, departLane="0", departPos=str(x), departSpeed=str(v))
        ts.simulationStep()  # insertion: nobody moves
        ts.vehicle.setSpeedMode(ids[0], settings.av_speed_mode)
        xs, vs = [], []
        for speed in profile:
            ts.vehicle.setSpeed(ids[0], float(speed))
            ts.simulationStep()
            row = [(scenario.lane_map[ts.vehicle.getLaneID(v)], ts.vehicle.getLanePosition(v), ts.vehicle.getSpeed(v))
                   for v in ids]
            xs.append([off + pos for (_, off), pos, _ in row])
            vs.append([speed for _, _, speed in row])
    finally:
        ts.close()
    return np.asarray(xs), np.asarray(vs)


def platoon(cfg: Config, duration: float = 30.0, settings: SumoSettings = SumoSettings(),
            av_followers: bool = False, reaccel: float = 1.5) -> dict:
    """Both simulators on the scripted platoon; largest |dx| and |dv| per vehicle and overall, and each
    vehicle's largest acceleration in each (``av_followers``: followers ``PLATOON_AV_FOLLOWERS`` are AVs;
    ``reaccel``: ``leader_profile``)."""
    pcfg = platoon_config(cfg)
    profile = leader_profile(int(round(duration / pcfg.sim.step_length)), pcfg.sim.step_length, reaccel)
    xz, vz = platoon_zmerge(pcfg, profile, av_followers=av_followers)
    xs, vs = platoon_sumo(pcfg, profile, settings, av_followers=av_followers)
    dx, dv = np.abs(xz - xs).max(axis=0), np.abs(vz - vs).max(axis=0)

    def max_accel(v):
        return (np.diff(v, axis=0).max(axis=0) / pcfg.sim.step_length).tolist()

    return dict(steps=len(profile), vehicles=len(dx), max_dx_m=dx.tolist(), max_dv_mps=dv.tolist(),
                is_av=platoon_is_av(av_followers).tolist(), max_accel_sumo=max_accel(vs),
                max_accel_zmerge=max_accel(vz),
                max_dx_overall_m=float(dx.max()), max_dv_overall_mps=float(dv.max()),
                min_follower_speed_sumo=float(vs[:, 1:].min()), min_follower_speed_zmerge=float(vz[:, 1:].min()),
                final_x_sumo=xs[-1].tolist(), final_x_zmerge=xz[-1].tolist())


def platoon_dawdling(cfg: Config, seeds: int = 30, duration: float = 30.0,
                     settings: SumoSettings = SumoSettings(), first_seed: int = 1) -> dict:
    """The platoon with Krauss drivers at ``cfg.driver.sigma`` > 0: ``seeds`` SUMO runs (``--seed``) beside as
    many zmerge runs (dawdling keys); per follower, the distribution over runs of its position at the end and
    of its mean speed, compared by a two-sample Kolmogorov-Smirnov test (``scipy.stats.ks_2samp``)."""
    from scipy.stats import ks_2samp

    pcfg = platoon_config(cfg)
    if pcfg.driver.model != "krauss" or not pcfg.driver.sigma > 0:
        raise ValueError("platoon_dawdling needs driver.model=krauss and driver.sigma > 0")
    profile = leader_profile(int(round(duration / pcfg.sim.step_length)), pcfg.sim.step_length)
    run_seeds = list(range(first_seed, first_seed + seeds))
    xz, vz = platoon_zmerge(pcfg, profile, run_seeds)
    sumo = [platoon_sumo(pcfg, profile, settings, seed) for seed in run_seeds]
    xs, vs = np.stack([x for x, _ in sumo]), np.stack([v for _, v in sumo])
    sigma0 = platoon_zmerge(replace(pcfg, driver=dict(sigma=0.0)), profile)[0]
    followers = []
    for i in range(1, xs.shape[2]):
        row = dict(vehicle=i)
        for name, a, b in (("final_x", xs[:, -1, i], xz[:, -1, i]), ("mean_speed", vs[:, :, i].mean(1), vz[:, :, i].mean(1))):
            test = ks_2samp(a, b)
            row.update({f"{name}_sumo_mean": float(a.mean()), f"{name}_sumo_std": float(a.std(ddof=1)),
                        f"{name}_zmerge_mean": float(b.mean()), f"{name}_zmerge_std": float(b.std(ddof=1)),
                        f"{name}_ks": float(test.statistic), f"{name}_p": float(test.pvalue)})
        row["final_x_lag_behind_sigma0_m"] = float(sigma0[-1, i] - xs[:, -1, i].mean())
        followers.append(row)
    return dict(seeds=seeds, steps=len(profile), sigma=pcfg.driver.sigma, followers=followers)


def insertion_events(state, inserted, length: float):
    """(speeds, bumper gaps to the lane's next vehicle ahead, NaN without one) of the vehicles ``inserted`` into
    ``state`` (NumPy views of one environment's ``SimState`` after its step)."""
    veh = state.vehicles
    act, x, v, lane = (np.asarray(a) for a in (veh.active, veh.x, veh.v, veh.lane))
    speeds, gaps = [], []
    for i in np.flatnonzero(np.asarray(inserted) & act):
        ahead = act & (lane == lane[i]) & (x > x[i])
        speeds.append(float(v[i]))
        gaps.append(float(x[ahead].min() - length - x[i]) if ahead.any() else float("nan"))
    return speeds, gaps


def lane_tails(cfg: Config, state, inserted, front_offset: float = 0.0) -> tuple:
    """Per lane, what an insertion in this step saw: (bumper gap from an inserted front to the lane's last vehicle,
    that vehicle's speed, whether there is one), the vehicles inserted in the step left out. An inserted front
    is one length from the lane start, plus ``front_offset`` (SUMO's departPos="base" adds POSITION_EPS)."""
    veh = state.vehicles
    act, x, v, lane = (np.asarray(a) for a in (veh.active, veh.x, veh.v, veh.lane))
    others = act & ~np.asarray(inserted)
    r, d = cfg.road, cfg.driver
    gaps, speeds, has = [], [], []
    for lane_id in range(r.num_lanes):
        front = (r.ramp_start if lane_id == 0 else 0.0) + d.length + front_offset
        mine = np.flatnonzero(others & (lane == lane_id))
        tail = mine[np.argmin(x[mine])] if mine.size else None
        gaps.append(float(x[tail] - d.length - front) if tail is not None else 1e6)
        speeds.append(float(v[tail]) if tail is not None else 0.0)
        has.append(tail is not None)
    return np.asarray(gaps), np.asarray(speeds), np.asarray(has)


def insertion(cfg: Config, seeds: int = 3, envs: int = 8, duration: float = 120.0,
              settings: SumoSettings = SumoSettings(), first_seed: int = 1) -> dict:
    """Insertion of ``cfg``'s HV traffic (PR 0, ``traffic.depart_speed``, ``driver.model``) in both simulators.

    Per event in SUMO: every insertion and every step a lane's waiting vehicles were held back, beside what the
    fast simulator's rule (``zmerge_jax.dynamics.insertion.depart``) decides on the same tail (gap and speed of
    the lane's last vehicle in SUMO's state): the share of SUMO's insertions it allows, the largest difference
    of its speed from SUMO's, the share of SUMO's holds it also holds. In distribution: every inserted vehicle's
    speed and bumper gap to the vehicle ahead, and the inflow, from an empty road (SUMO ``seeds`` runs beside
    ``envs`` fast-simulator roads)."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.agents.reference import POLICIES
    from zmerge_jax.dynamics.idm import desired_speed
    from zmerge_jax.dynamics.insertion import depart
    from zmerge_jax.simulator import Simulator
    from sumo_validate.env import SumoMergeEnv

    hv = replace(cfg, traffic=dict(penetration_rate=0.0))
    steps = int(round(duration / hv.sim.step_length))
    sumo_speeds, sumo_gaps = [], []
    seen = dict(inserted=[], held=[])  # (gap, tail speed, has tail, SUMO's speed, lane)
    offsets = []
    with SumoMergeEnv(hv, settings, duration) as twin:
        keep = jax.jit(POLICIES["keep"](twin.env))
        for seed in range(first_seed, first_seed + seeds):
            obs, state = twin.reset(seed)
            backlog = np.zeros(hv.road.num_lanes, np.int64)
            key = jax.random.PRNGKey(seed)
            for _ in range(steps):
                obs, state, _, _, info = twin.step(key, keep(key, obs, state, twin.params))
                snap, events = jax.device_get((info["sim_state"], info["events"]))
                x_new = np.asarray(snap.vehicles.x)[np.asarray(events.inserted)]
                lane_new = np.asarray(snap.vehicles.lane)[np.asarray(events.inserted)]
                starts = np.where(lane_new == 0, hv.road.ramp_start, 0.0) + hv.driver.length
                offsets += (x_new - starts).tolist()  # where SUMO puts an inserted front
                s, g = insertion_events(snap, events.inserted, hv.driver.length)
                sumo_speeds += s
                sumo_gaps += g
                waiting = backlog + np.asarray(events.arrivals)
                offset = float(np.median(offsets)) if offsets else 0.0
                gaps, tail_v, has = lane_tails(hv, snap, events.inserted, offset)
                lanes, v, act = (np.asarray(a) for a in (snap.vehicles.lane, snap.vehicles.v, snap.vehicles.active))
                for lane_id in range(hv.road.num_lanes):
                    new = np.flatnonzero(np.asarray(events.inserted) & act & (lanes == lane_id))
                    if new.size:
                        seen["inserted"].append((gaps[lane_id], tail_v[lane_id], has[lane_id], float(v[new[0]]),
                                                 lane_id))
                    elif waiting[lane_id] > 0:
                        seen["held"].append((gaps[lane_id], tail_v[lane_id], has[lane_id], np.nan, lane_id))
                backlog = np.asarray(snap.backlog)
    sim, params = Simulator.from_config(hv)
    v0 = desired_speed(params.driver, params.road.speed_limit)

    def rule(rows):
        a = np.asarray(rows, np.float64).reshape(-1, 5)
        fits, speed = depart(params, jnp.asarray(a[:, 0], jnp.float32), jnp.asarray(a[:, 1], jnp.float32),
                             jnp.asarray(a[:, 2] > 0), v0, sim.driver_model, sim.depart_speed)
        return np.asarray(fits), np.asarray(speed, np.float64), a[:, 3]

    fits_in, speed_in, sumo_in = rule(seen["inserted"])
    fits_held, _, _ = rule(seen["held"])
    diff = np.abs(speed_in - sumo_in)
    worst = np.argsort(-diff)[:5]
    rows_in = np.asarray(seen["inserted"], np.float64).reshape(-1, 5)
    events = dict(sumo_insertions=len(sumo_in), sumo_front_offset_m=float(np.median(offsets)),
                  allowed_share=float(fits_in.mean()),
                  max_speed_diff_mps=float(diff.max()), within_001_share=float(np.mean(diff < 0.01)),
                  worst=[dict(lane=int(rows_in[i, 4]), gap=float(rows_in[i, 0]), tail_speed=float(rows_in[i, 1]),
                              sumo_speed=float(sumo_in[i]), rule_speed=float(speed_in[i])) for i in worst],
                  sumo_holds=len(fits_held), held_share=float((~fits_held).mean()) if len(fits_held) else 1.0)

    step = jax.jit(jax.vmap(sim.step, in_axes=(0, 0, None)))
    states = jax.vmap(sim.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(hv.seed), envs), params)
    zm_speeds, zm_gaps = [], []
    key = jax.random.PRNGKey(hv.seed + 1)
    for _ in range(steps):
        key, sub = jax.random.split(key)
        states, events_z = step(jax.random.split(sub, envs), states, params)
        host, inserted = jax.device_get((states, events_z.inserted))
        for e in range(envs):
            s, g = insertion_events(jax.tree_util.tree_map(lambda a: a[e], host), inserted[e], hv.driver.length)
            zm_speeds += s
            zm_gaps += g
    hours = duration / 3600.0

    def stats(speeds, gaps, runs):
        speeds, gaps = np.asarray(speeds), np.asarray(gaps)
        behind = np.isfinite(gaps)
        return dict(inserted=len(speeds), inflow_veh_per_h=len(speeds) / runs / hours,
                    speed_mean=float(speeds.mean()), speed_min=float(speeds.min()),
                    at_desired_share=float(np.mean(speeds >= float(v0) - 1e-3)),
                    gap_min=float(gaps[behind].min()),
                    speed_quartiles=np.percentile(speeds, [25, 50, 75]).tolist(),
                    gap_quartiles=np.percentile(gaps[behind], [25, 50, 75]).tolist(), runs=runs)

    return dict(depart_speed=hv.traffic.depart_speed, model=hv.driver.model, duration=duration, events=events,
                sumo=stats(sumo_speeds, sumo_gaps, seeds), zmerge=stats(zm_speeds, zm_gaps, envs))


def traffic(config: str | Path = DEFAULT_CONFIG, overrides: tuple = (), seeds: int = 3, duration: float = 300.0,
            envs: int = 8, settings: SumoSettings = SumoSettings(), out: Path | None = None) -> dict:
    """HV traffic (PR 0) of ``config`` + ``overrides`` in both simulators (module docstring)."""
    import tempfile

    import jax

    from zmerge_jax.metrics import summarize
    from zmerge_jax.rollout import rollout
    from zmerge_jax.simulator import Simulator
    from sumo_validate.evaluate import EvalSpec, run_seeds

    overrides = tuple(overrides) + ("traffic.penetration_rate=0.0",)
    spec = EvalSpec(config=str(config), overrides=overrides, policy="keep", duration=duration, settings=settings)
    out = Path(out or tempfile.mkdtemp(prefix="zmerge_parity_"))
    sumo = run_seeds(spec, list(range(1, seeds + 1)), out, workers=min(seeds, 2), show_progress=False)
    hv = load_config(config, list(overrides))
    sim, params = Simulator.from_config(hv)
    steps = int(round(duration / hv.sim.step_length))
    _, metrics = rollout(sim, jax.random.PRNGKey(hv.seed), params, envs, steps)
    zmerge = summarize({k: np.asarray(v).sum(axis=0) for k, v in metrics.items()}, envs, steps, hv.sim.step_length)
    zmerge.update({k: zmerge[k] / envs for k in PER_RUN_TOTALS})  # totals over envs -> per run, as SUMO's per seed
    return dict(sumo=sumo["aggregate"], zmerge=zmerge, seeds=seeds, envs=envs, duration=duration,
                failed=sumo["failed"], sumo_results=str(out / "results.json"))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["scenes"]:
        from sumo_validate import scenes
        return scenes.main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m sumo_validate.parity", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("probe", choices=("platoon", "dawdling", "insertion", "traffic", "scenes"))
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--duration", type=float, default=None, help="s (default: 30 platoon, 300 traffic)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    if args.probe == "dawdling":
        result = platoon_dawdling(replace(cfg, driver=dict(model="krauss")), args.seeds, args.duration or 30.0)
        if not args.json:
            print(f"platoon, Krauss sigma {result['sigma']}: {result['seeds']} SUMO seeds | {result['seeds']} zmerge keys")
            for row in result["followers"]:
                print(f"  vehicle {row['vehicle']}: end x {row['final_x_sumo_mean']:.3f} +- {row['final_x_sumo_std']:.3f}"
                      f" | {row['final_x_zmerge_mean']:.3f} +- {row['final_x_zmerge_std']:.3f} m (KS p "
                      f"{row['final_x_p']:.2f}); mean speed KS p {row['mean_speed_p']:.2f}")
    elif args.probe == "insertion":
        result = insertion(cfg, args.seeds, args.envs, args.duration or 60.0)
        if not args.json:
            ev = result["events"]
            print(f"insertion ({result['model']}, departSpeed {result['depart_speed']}): {ev['sumo_insertions']} SUMO "
                  f"insertions, {100 * ev['allowed_share']:.1f} % allowed by the rule, speed within "
                  f"{ev['max_speed_diff_mps']:.2e} m/s; {ev['sumo_holds']} holds, {100 * ev['held_share']:.1f} % held")
            for name in ("sumo", "zmerge"):
                r = result[name]
                print(f"  {name:<6} inflow {r['inflow_veh_per_h']:.0f} veh/h, speed quartiles "
                      f"{', '.join(f'{q:.2f}' for q in r['speed_quartiles'])} m/s, gap quartiles "
                      f"{', '.join(f'{q:.2f}' for q in r['gap_quartiles'])} m")
    elif args.probe == "platoon":
        result = platoon(cfg, args.duration or 30.0)
        if not args.json:
            print(f"platoon: leader + {result['vehicles'] - 1} IDM followers, {result['steps']} steps of "
                  f"{cfg.sim.step_length} s")
            for i, (dx, dv) in enumerate(zip(result["max_dx_m"], result["max_dv_mps"])):
                print(f"  vehicle {i}: max |dx| {dx:.2e} m, max |dv| {dv:.2e} m/s")
            print(f"  slowest follower: SUMO {result['min_follower_speed_sumo']:.3f} m/s, "
                  f"zmerge {result['min_follower_speed_zmerge']:.3f} m/s")
    else:
        result = traffic(args.config, tuple(args.overrides), args.seeds, args.duration or 300.0, args.envs)
        if not args.json:
            print(f"HV traffic (PR 0), {result['duration']:.0f} s: SUMO {result['seeds']} seeds (mean +- std) | "
                  f"zmerge {result['envs']} envs")
            for key, label, fmt in TRAFFIC_METRICS:
                s = result["sumo"].get(key, {})
                print(f"  {label:<36} {fmt.format(s.get('mean', float('nan'))):>8} +- "
                      f"{fmt.format(s.get('std', float('nan'))):<7} | {fmt.format(result['zmerge'][key]):>8}")
    if args.json:
        print(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
