"""Fitting the fast simulator to SUMO, and the fast side of the sim-to-sim sweeps.

Both sides of the sim-to-sim comparison (docs/sim2sim.md) are measured by the same definitions
(``metrics.merge_stats`` and ``metrics.traffic_summary``); ``loss`` is the mean of
((fast - SUMO) / tolerance)^2 over the compared metrics and demand levels.

The fast side runs many parameter sets at once: ``simulate`` vmaps ``G`` groups of parameters (candidate x
demand level) over ``E`` roads each, with the same road keys in every group (common random numbers), so
that candidates differ by their parameters and not by their luck. ``search`` is a cross-entropy search over
the log of the ``surrogate`` scales (``CalibrateConfig``): each round draws ``population`` scale vectors,
runs them all in one compiled call, and refits a Gaussian to the ``elites`` best.

``fast_traffic`` and ``fast_trajectory`` are the fast side of the sim-to-sim sweeps (the SUMO side is
``sumo_validate.sweeps``); ``calibrated_config`` reads a fitted ``surrogate`` back.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from zmerge_jax.config import CalibrateConfig, Config, DriverConfig, load_config, replace, to_dict
from zmerge_jax.metrics import merge_stats, traffic_summary
from zmerge_jax.rollout import scan_steps
from zmerge_jax.simulator import Simulator
from zmerge_jax.types import SimParams

SPREAD_FLOOR = 0.05      # smallest std of a log-scale in the search (keeps a round from collapsing)


@partial(jax.jit, static_argnames=("sim", "num_envs", "num_steps", "per_road", "record"))
def simulate(sim: Simulator, params: SimParams, key: jax.Array, num_envs: int, num_steps: int,
             per_road: bool = False, record: bool = False):
    """``G`` parameter groups (leaves with a leading G axis) x ``num_envs`` roads from an empty road.

    Every group runs the same ``num_envs`` road keys. Returns the per-step metrics and merge stats of each
    group summed over its roads: dict of (G, T) (``merge_bins``: (G, T, B)); with ``per_road`` (static), each
    road's own: (G, E, T) (``merge_bins``: (G, E, T, B)). With ``record`` (static, implies ``per_road``):
    ``(metrics, Trajectory)``, the trajectory's leaves (G, E, T, N), every road's vehicles after each step.
    """
    k_reset, k_run = jax.random.split(key)
    reset_keys, run_keys = jax.random.split(k_reset, num_envs), jax.random.split(k_run, num_envs)

    def group(p):
        states = jax.vmap(sim.reset, in_axes=(0, None))(reset_keys, p)
        per_env, traj = jax.vmap(lambda s, k: scan_steps(sim, p, s, k, num_steps, record=record,
                                                         extra=merge_stats)[1])(states, run_keys)
        if record:
            return per_env, traj
        return per_env if per_road else {k: jnp.sum(v, axis=0) for k, v in per_env.items()}

    return jax.vmap(group)(params)


def stack(trees: list):
    """One pytree with a leading axis from a list of equal-structured pytrees."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def demand_params(params: SimParams, factor) -> SimParams:
    """``params`` with both demand flows multiplied by ``factor``."""
    t = params.traffic
    return params.replace(traffic=t.replace(mainline_flow=t.mainline_flow * factor, ramp_flow=t.ramp_flow * factor))


def scaled_params(params: SimParams, names: tuple, scales) -> SimParams:
    """``params`` with ``driver.<names[i]>`` multiplied by ``scales[i]``."""
    d = params.driver
    return params.replace(driver=d.replace(**{n: getattr(d, n) * scales[i] for i, n in enumerate(names)}))


def scale_bounds(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of each calibrated parameter's scale: ``calibrate.scale_min/max``, narrowed so that the scaled
    ``driver.*`` value stays inside its allowed range (``lc_cooperative`` <= 1)."""
    c = cfg.calibrate
    meta = {f.name: f.metadata for f in dataclasses.fields(DriverConfig)}
    lo, hi = [], []
    for name in c.params:
        base = getattr(cfg.driver, name)
        top = meta[name].get("hi")
        hi.append(min(c.scale_max, top / base) if top is not None and base > 0 else c.scale_max)
        lo.append(c.scale_min)
    return np.asarray(lo), np.asarray(hi)


def loss(fast: dict, sumo: dict, metrics: tuple, tolerances: tuple) -> float:
    """Mean of ((fast - SUMO) / tolerance)^2 over ``metrics`` and the demand levels both dicts hold
    (``{demand: summary}``; SUMO summaries hold means). A metric that SUMO leaves undefined (NaN, e.g. no
    resolved ramp vehicle) is skipped; one that only the fast simulator leaves undefined costs 100."""
    terms = []
    for d, target in sumo.items():
        for m, tol in zip(metrics, tolerances):
            t, f = target[m], fast[d][m]
            if not math.isfinite(t):
                continue
            terms.append(((f - t) / tol) ** 2 if math.isfinite(f) else 100.0)
    return float(np.mean(terms)) if terms else math.nan


class FastRunner:
    """The fast simulator on ``demands`` x candidate scale vectors, one compiled call per batch size.

    ``run(scales (P, K))`` -> per candidate ``{demand: traffic_summary}`` (with ``keep_series``, each also
    holds its per-step ``series``, summed over the roads). The AVs (``penetration_rate``,
    default ``calibrate.penetration_rate``) drive as HVs: the bare simulator has no agents.
    """

    def __init__(self, cfg: Config, demands: tuple, envs: int, duration: float, seed: int,
                 penetration_rate: float | None = None):
        pr = cfg.calibrate.penetration_rate if penetration_rate is None else penetration_rate
        base = replace(cfg, surrogate=dict(params=[], scales=[]), traffic=dict(penetration_rate=pr))
        self.cfg, self.demands, self.envs = base, tuple(demands), envs
        self.sim, self.params = Simulator.from_config(base)
        self.names = cfg.calibrate.params
        if "length" in self.names:  # shorter vehicles fit more on the acceleration lane: advice for every slot
            self.sim = dataclasses.replace(self.sim, accel_slots=0)
        self.num_steps = int(round(duration / base.sim.step_length))
        self.key = jax.random.PRNGKey(seed)

    def run(self, scales, keep_series: bool = False) -> list:
        scales = np.asarray(scales, np.float32).reshape(-1, len(self.names))
        groups = [demand_params(scaled_params(self.params, self.names, jnp.asarray(s)), d)
                  for s in scales for d in self.demands]
        series = jax.device_get(simulate(self.sim, stack(groups), self.key, self.envs, self.num_steps))
        dt = self.cfg.sim.step_length
        out = []
        for i in range(len(scales)):
            per_demand = {}
            for j, d in enumerate(self.demands):
                g = i * len(self.demands) + j
                group = {k: v[g] for k, v in series.items()}
                per_demand[d] = traffic_summary(group, self.envs, self.num_steps, dt)
                if keep_series:
                    per_demand[d]["series"] = group
            out.append(per_demand)
        return out


def search(cfg: Config, targets: dict, progress: bool = True) -> dict:
    """Cross-entropy search of the ``surrogate`` scales against SUMO ``targets`` (``{demand: summary}``).

    Round 0's first candidate is the identity (all scales 1), so the uncalibrated loss is measured on the same
    roads. Returns ``best_scales``, ``best_loss``, ``identity_loss`` and the per-round ``history``.
    """
    from tqdm import tqdm

    c: CalibrateConfig = cfg.calibrate
    lo, hi = scale_bounds(cfg)
    log_lo, log_hi = np.log(lo), np.log(hi)
    runner = FastRunner(cfg, tuple(targets), c.envs, c.duration, c.seed)
    rng = np.random.default_rng(c.seed)
    mu, sigma = np.zeros(len(c.params)), np.full(len(c.params), c.init_spread)
    best = dict(loss=math.inf, scales=np.ones(len(c.params)))
    identity_loss, history = math.nan, []
    rounds = tqdm(range(c.iterations), desc="calibrate", unit="round", disable=not progress)
    for r in rounds:
        log_s = np.clip(mu + sigma * rng.standard_normal((c.population, len(c.params))), log_lo, log_hi)
        if r == 0:
            log_s[0] = 0.0
        scales = np.exp(log_s)
        losses = np.array([loss(f, targets, c.metrics, c.tolerances) for f in runner.run(scales)])
        losses = np.where(np.isfinite(losses), losses, math.inf)
        if r == 0:
            identity_loss = float(losses[0])
        order = np.argsort(losses)
        elite = log_s[order[:c.elites]]
        mu, sigma = elite.mean(axis=0), np.maximum(elite.std(axis=0), SPREAD_FLOOR)
        if losses[order[0]] < best["loss"]:
            best = dict(loss=float(losses[order[0]]), scales=scales[order[0]])
        history.append(dict(round=r, best_loss=float(losses[order[0]]), median_loss=float(np.median(losses)),
                            best_so_far=best["loss"], mean_scales=np.exp(mu).tolist()))
        rounds.set_postfix(loss=f"{best['loss']:.3f}")
    return dict(params=list(c.params), best_scales=[float(s) for s in best["scales"]], best_loss=best["loss"],
                identity_loss=identity_loss, history=history)


# ---- the fast side of the sim-to-sim sweeps (the SUMO side: sumo_validate.sweeps) ----
def surrogate_scales(cfg: Config) -> list:
    """``cfg.surrogate`` as one scale per ``cfg.calibrate.params`` entry (1 where it sets none)."""
    given = dict(zip(cfg.surrogate.params, cfg.surrogate.scales))
    unfitted = [p for p in given if p not in cfg.calibrate.params]
    if unfitted:
        raise ValueError(f"surrogate.params {unfitted} are not in calibrate.params {list(cfg.calibrate.params)}")
    return [float(given.get(p, 1.0)) for p in cfg.calibrate.params]


def fast_traffic(cfg: Config, demands, envs: int, duration: float, seed: int, scales=None,
                 penetration_rate: float | None = None, keep_series: bool = False) -> dict:
    """The fast simulator at each demand factor with ``surrogate`` scales ``scales`` (None: ``cfg.surrogate``,
    ``surrogate_scales``): ``{factor: traffic_summary}``."""
    runner = FastRunner(cfg, tuple(demands), envs, duration, seed, penetration_rate)
    return runner.run([surrogate_scales(cfg) if scales is None else scales], keep_series)[0]


def fast_trajectory(cfg: Config, factor: float, penetration_rate: float, duration: float, seed: int):
    """One fast-simulator road of ``cfg`` (its ``surrogate`` applied) at ``factor`` x demand: a ``Trajectory``."""
    sim, params = Simulator.from_config(replace(cfg, traffic=dict(penetration_rate=penetration_rate)))
    params = demand_params(params, factor)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed))
    steps = int(round(duration / cfg.sim.step_length))
    run = jax.jit(lambda p, s, k: scan_steps(sim, p, s, k, steps, record=True)[1][1])
    return jax.device_get(run(params, sim.reset(k_reset, params), k_run))


def calibrated_config(path: str | Path, base: Config | None = None) -> Config:
    """``base`` (default: the defaults) with the ``surrogate`` of the calibrated config at ``path``."""
    fitted = load_config(path)
    return replace(base or Config(), surrogate=to_dict(fitted.surrogate))
