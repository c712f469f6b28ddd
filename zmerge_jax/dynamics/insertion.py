"""Poisson arrivals per lane, a per-lane backlog, and safe insertion "as fast as safe".

Each step every lane draws Poisson(flow / 3600 x dt) arrivals into its backlog (as SUMO's
``period="exp(rate)"`` flows do). At most one waiting vehicle per lane is inserted per step, with its
back at the lane start, when the gap to the last vehicle of that lane is at least minGap; its speed is
the largest v <= v0 with ``gap - s0 >= secure_gap(v, v_tail)``, so that IDM needs no more than its
comfortable braking (SUMO ``departSpeed="max"``; Krauss drivers: its safe speed, ``krauss.insertion_speed``).
With ``traffic.depart_speed="desired"`` a vehicle enters only at the desired speed and waits until that is
safe (SUMO ``departSpeed="desired"``; ``depart``). A new vehicle is an AV with probability equal to
the penetration rate. A slot freed in this step is not reused before the next, so a slot never holds
two vehicles within one step's events.

When every slot is taken (``traffic.max_vehicles``), a lane whose waiting vehicle would fit on the road
inserts nothing that step: the vehicle stays in the backlog. Such lane-steps are returned as ``starved``
(counted as ``Counters.slot_starved``, reported by ``metrics.summarize``), so that a road with too few
slots under-inserts loudly rather than silently (the SUMO twin raises instead).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics import idm, krauss
from zmerge_jax.dynamics.gather import materialize, prefix_count, take
from zmerge_jax.road import lane_start
from zmerge_jax.types import SimParams, VehicleState

SECONDS_PER_HOUR = 3600.0


INSERTION_SETTLE_ACCEL = 1.0  # m/s^2: SUMO stops iterating when one more IDM step changes v by < this x dt
INSERTION_ITERATIONS = 32     # enough for every gap and leader speed (at most 28 seen on a 0-400 m grid)


def insertion_speed(params: SimParams, gap, v_tail, has_tail, v0):
    """SUMO's departSpeed="max" for IDM (MSCFModel_IDM::insertionFollowSpeed, iterated).

    Starting at v = v0: keep v if ``gap - s0 >= secure_gap(v, v_tail)``; otherwise take one IDM step
    v2 = _v(v) and a second v3 = _v(v2); return v2 once v2 - v3 < 1 m/s^2 x dt, else repeat from v2.
    ``gap`` is the bumper gap to the tail vehicle. With a backlog behind a slow tail this inserts at 0 m/s,
    as SUMO does (an exact fit to 677 SUMO insertions, docs/model.md).
    """
    d = params.driver
    dt = params.sim.step_length
    room = gap - d.min_gap

    def body(_, carry):
        v, done = carry
        secure = room >= idm.secure_gap(d, v, v_tail)
        v2 = idm.idm_speed(d, v, gap, v_tail, v0, d.min_gap, dt, idm.free_term(d, v, v0, in_chain=True))
        v3 = idm.idm_speed(d, v2, gap, v_tail, v0, d.min_gap, dt, idm.free_term(d, v2, v0, in_chain=True))
        settled = v2 - v3 < INSERTION_SETTLE_ACCEL * dt
        v_new = jnp.where(done | secure, v, v2)
        return v_new, done | secure | settled

    # Unrolled: the iterations fuse into a few kernels instead of a loop of small ones (same arithmetic); the free
    # term ``in_chain``, as a cond would split them again.
    v, _ = jax.lax.fori_loop(0, INSERTION_ITERATIONS, body, (jnp.broadcast_to(v0, gap.shape), ~has_tail), unroll=True)
    return jnp.where(has_tail, v, v0)


POISSON_KNUTH_MAX_RATE = 10.0  # jax.random.poisson draws by Knuth's method below this rate, by rejection above


def _poisson_knuth(key, lam):
    """Knuth's Poisson sampler exactly as ``jax.random.poisson`` runs it for rates below 10 (same bits)."""
    def body(carry):
        i, k, rng, log_prod = carry
        rng, sub = jax.random.split(rng)
        k = jnp.where(log_prod > -lam, k + 1, k)
        return i + 1, k, rng, log_prod + jnp.log(jax.random.uniform(sub, lam.shape, jnp.float32))

    def cond(carry):
        return jnp.any(carry[3] > -lam)

    init = (0, jnp.zeros(lam.shape, jnp.int32), key, jnp.zeros(lam.shape, jnp.float32))
    return jnp.where(lam == 0, 0, jax.lax.while_loop(cond, body, init)[1] - 1)


def poisson(key, lam):
    """(L,) int32 Poisson(lam) draws, the same values as ``jax.random.poisson(key, lam)``.

    ``jax.random.poisson`` runs its rejection sampler beside Knuth's and selects; arrival rates per step
    are far below 10, so this runs Knuth's alone and falls back to JAX's sampler only when a rate is not.
    """
    return jax.lax.cond(jnp.all(lam < POISSON_KNUTH_MAX_RATE), _poisson_knuth,
                        lambda k, r: jax.random.poisson(k, r, r.shape).astype(jnp.int32), key, lam)


def depart(params: SimParams, gap, v_tail, has_tail, v0, model: str = "idm", depart_speed: str = "max"):
    """(fits, speed): whether a waiting vehicle may enter behind a tail at bumper ``gap`` (speed ``v_tail``), and
    at which speed. ``model`` (``driver.model``) decides the safe insertion speed; ``depart_speed``
    (``traffic.depart_speed``, both static): ``"max"`` inserts at that speed once the gap covers minGap,
    ``"desired"`` only where it reaches the desired speed v0, at v0 (SUMO departSpeed="desired": an unsafe
    desired speed delays the insertion instead of lowering the speed)."""
    d = params.driver
    if model == "krauss":
        speed = krauss.insertion_speed(d, gap, v_tail, has_tail, v0, params.sim.step_length)
    else:
        speed = insertion_speed(params, gap, v_tail, has_tail, v0)
    fits = ~has_tail | (gap >= d.min_gap)
    if depart_speed == "desired":
        return fits & (speed >= v0), jnp.broadcast_to(v0, jnp.shape(speed))
    return fits, speed


def insert_arrivals(key_arrive, key_type, params: SimParams, veh: VehicleState, backlog, next_id, step,
                    num_lanes: int, free, model: str = "idm", depart_speed: str = "max"):
    """Draw arrivals, insert what fits into ``free`` slots.

    Returns (veh, backlog, inserted (N,), arrivals (L,), next_id, starved (L,) bool: a lane that would have
    inserted but found no free slot). ``model`` and ``depart_speed``: see ``depart``."""
    d, road, traffic = params.driver, params.road, params.traffic
    n = veh.x.shape[-1]
    lanes = jnp.arange(num_lanes, dtype=jnp.int32)
    flow = jnp.where(lanes == 0, traffic.ramp_flow, traffic.mainline_flow)
    arrivals = poisson(key_arrive, flow / SECONDS_PER_HOUR * params.sim.step_length)
    backlog = backlog + arrivals

    front = lane_start(road, lanes) + d.length  # (L,) front bumper of an inserted vehicle
    in_lane = veh.active[None, :] & (veh.lane[None, :] == lanes[:, None])  # (L, N)
    back = jnp.where(in_lane, (veh.x - d.length)[None, :], jnp.inf)
    # The tail (argmin of the back): the lowest slot at the smallest back; two plain reductions.
    slots = jnp.arange(n, dtype=jnp.int32)
    tail_back = jnp.min(back, axis=1)
    has_tail = jnp.any(in_lane, axis=1)
    tail = jnp.min(jnp.where(in_lane & (back == tail_back[:, None]), slots, n), axis=1)
    tail = jnp.where(has_tail, tail, 0)
    gap = take(veh.x, tail) - d.length - front
    v0 = idm.desired_speed(d, road.speed_limit)
    # (L,) stored once: the unrolled iteration is a long chain that XLA would otherwise recompute per slot.
    fits, speed = depart(params, gap, take(veh.v, tail), has_tail, v0, model, depart_speed)
    speed = materialize(speed)
    want = (backlog > 0) & fits

    # The k-th inserting lane takes the k-th free slot (the lowest slot of that free rank).
    rank = jnp.cumsum(want) - 1
    free_rank = prefix_count(free) - 1
    match = free[None, :] & (free_rank[None, :] == rank[:, None])  # (L, N)
    first = jnp.min(jnp.where(match, slots, n), axis=1)
    ok = want & (first < n)
    slot = jnp.where(ok, first, n)  # n = dropped

    # (L,) stored once: XLA would otherwise recompute the random bits in every per-slot consumer.
    is_av = materialize(jax.random.bernoulli(key_type, traffic.penetration_rate, (num_lanes,)))
    ids = next_id + jnp.cumsum(ok) - 1

    # The lanes take distinct slots: each field is a per-slot select over the lanes, no scatter.
    hits = [slots == slot[k] for k in range(num_lanes)]

    def put(field, value):
        value = jnp.broadcast_to(value, (num_lanes,)).astype(field.dtype)
        for k in range(num_lanes):
            field = jnp.where(hits[k], value[k], field)
        return field

    veh = veh.replace(
        active=put(veh.active, True), vehicle_id=put(veh.vehicle_id, ids), x=put(veh.x, front),
        v=put(veh.v, speed), accel=put(veh.accel, 0.0), lane=put(veh.lane, lanes), is_av=put(veh.is_av, is_av),
        from_ramp=put(veh.from_ramp, lanes == 0), min_gap=put(veh.min_gap, d.min_gap),
        speed_gain_left=put(veh.speed_gain_left, 0.0), speed_gain_right=put(veh.speed_gain_right, 0.0),
        keep_right=put(veh.keep_right, 0.0), merge_blocked=put(veh.merge_blocked, False),
        coop_blocked=put(veh.coop_blocked, False),
        stopped=put(veh.stopped, False), lane_changes=put(veh.lane_changes, 0), depart_step=put(veh.depart_step, step),
    )
    inserted = put(jnp.zeros((n,), bool), True)
    backlog = backlog - ok.astype(jnp.int32)
    starved = want & (first >= n)
    return veh, backlog, inserted, arrivals, next_id + jnp.sum(ok).astype(jnp.int32), starved
