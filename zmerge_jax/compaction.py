"""A batch of environments stepped on compacted slot views: the same results, fewer slots to compute.

A road holds up to ``num_slots`` vehicles (128, enough for a jammed segment), but at the default demand
most environments carry about 20 to 45 and a few jam up to about 75 (BENCHMARKS.md). Every pass of the
step runs over all slots, so most of the work is on empty ones. New vehicles take the lowest free slots,
so the vehicles of a road that is not jammed sit in its first slots. ``step_batch`` steps a batch of E
environments on *views*, their first slots, in tiers of view sizes (32, then 48 by default):

- an environment fits a view of ``view_slots`` when all its vehicles sit in those first slots with room
  for one insertion per lane there (at most ``view_slots - num_lanes`` vehicles);
- a step takes the smallest tier that all but L = ceil(E x ``large_share``) environments fit; all E are
  stepped on that view in place, and the L that do not fit (topped up with fitting ones) on all slots too;

and falls back to all slots for the whole batch in a step where more than L environments fit no tier.
A view keeps every rule of the full step: it holds every vehicle, slot numbers are the same (ties broken
by slot are broken the same way), the packed keys keep the full road's bit layout
(``Simulator.key_slots``, so positions quantise the same), and it holds the lowest free slots, so
insertion (at most one vehicle per lane per step, into the lowest free slots) fills the same slots. The
slots past a view are empty throughout the step; they get what the full step leaves in an empty slot
(zero speed, acceleration and lane-change desires; no events). Randomness is drawn per environment
(arrivals and vehicle types per lane), so an environment's draws do not depend on its tier.
``tests/test_compaction.py`` checks the results against stepping all slots.

The tier is chosen per step from the state, so a batch is a chain of ``lax.cond`` (all branches compiled,
one runs). This is why it works on a batch rather than under ``vmap``: under ``vmap`` of a per-environment
step the condition would be batched and XLA would run every branch.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics.neighbours import INACTIVE_KEY
from zmerge_jax.types import SimState, StepEvents, VehicleState


def bucket_sizes(num_envs: int, large_share: float) -> tuple[int, int]:
    """(environments on a view, environments on all slots) for a batch of ``num_envs``."""
    large = min(num_envs, max(1, math.ceil(num_envs * large_share)))
    return num_envs - large, large


def fits_view(active, view_slots: int, num_lanes: int):
    """() bool: every vehicle of the road (``active`` (N,)) is in the first ``view_slots`` slots, with a free
    slot there for an insertion in every lane."""
    beyond = jnp.arange(active.shape[-1]) >= view_slots
    return ~jnp.any(active & beyond) & (jnp.sum(active) <= view_slots - num_lanes)


def view(tree, view_slots: int):
    """The first ``view_slots`` slots of every (N, ...) leaf of ``tree``."""
    return jax.tree.map(lambda a: a[:view_slots], tree)


def put_back(base, part):
    """``base`` with its first slots replaced by the view's values ``part``, leaf by leaf; a leaf of the same
    shape in both (a per-environment value) is ``part``'s."""
    def one(b, p):
        return p if b.shape == p.shape else jnp.concatenate([p, b[p.shape[0]:]])
    return jax.tree.map(one, base, part)


def state_view(state: SimState, view_slots: int) -> SimState:
    """One environment's state on its first ``view_slots`` slots (its active keys sort first and all fit)."""
    return state.replace(vehicles=view(state.vehicles, view_slots), sorted_keys=state.sorted_keys[:view_slots])


def empty_after_step(veh: VehicleState) -> VehicleState:
    """What a step leaves in slots that are empty before and after it (``Simulator.step``)."""
    z = jnp.zeros_like(veh.v)
    return veh.replace(v=z, accel=z, speed_gain_left=z, speed_gain_right=z, keep_right=z,
                       merge_blocked=jnp.zeros_like(veh.merge_blocked), lookahead_speed=z, lc_advice=z + jnp.inf,
                       coop_blocked=jnp.zeros_like(veh.coop_blocked))


def state_unview(base: VehicleState, part: SimState) -> SimState:
    """The full state after a step computed on a view: the view's slots, then ``base``'s (e.g.
    ``empty_after_step`` of the state before)."""
    n, k = base.x.shape[-1], part.sorted_keys.shape[-1]
    keys = jnp.concatenate([part.sorted_keys, jnp.full((n - k,), INACTIVE_KEY, jnp.int32)])
    return part.replace(vehicles=put_back(base, part.vehicles), sorted_keys=keys)


def events_unview(part: StepEvents, num_slots: int) -> StepEvents:
    """The step's events on all slots (none past the view)."""
    base = jax.tree.map(lambda a: jnp.zeros((num_slots,) + a.shape[1:], a.dtype), part)
    return put_back(base.replace(arrivals=part.arrivals), part)


def step_batch(full_one, tiers, num_lanes: int, large_share: float, active, params, params_batched: bool, *args):
    """A batch of per-environment steps, ``full_one(params, *args)`` on all slots or on views.

    Every leaf of ``args`` (and of ``params`` if ``params_batched``) has a leading environment axis E;
    ``active`` (E, N) are the vehicles at the start of the step. ``tiers`` lists the views to try, smallest
    first, as ``(view_slots, view_one, unview_one)``: ``view_one(params, *args)`` steps one environment on
    its first ``view_slots`` slots and ``unview_one(params, args, out)`` turns its outputs into those on all
    slots.

    The step takes the first tier that all but L = ceil(E x ``large_share``) environments fit
    (``fits_view``); if none, all go on all slots. On a tier every environment is stepped on its view in
    place (the batch keeps its order); the L that do not fit, topped up with fitting ones, are gathered and
    stepped on all slots too, and each output leaf takes their rows in one pass. Returns what
    ``jax.vmap(full_one)`` returns, in the batch's order.
    """
    p_axis = 0 if params_batched else None

    def batch(fn):
        def run(p, *a):
            return jax.vmap(fn, in_axes=(p_axis,) + (0,) * len(a))(p, *a)
        return run

    full = batch(full_one)
    n_view, _ = bucket_sizes(active.shape[0], large_share)
    if n_view == 0 or not tiers:
        return full(params, *args)

    def on_tier(i, p, *a):
        if i == len(tiers):
            return full(p, *a)
        view_slots, view_one, unview_one = tiers[i]
        on_view = batch(view_one)
        fits = jax.vmap(lambda act: fits_view(act, view_slots, num_lanes))(active)
        enough = jnp.sum(fits) >= n_view

        # The views' outputs leave a ``cond`` of their own, so they are stored once on the view's slots:
        # XLA's CPU backend would otherwise fuse the step into the assembly on all slots below and recompute
        # it there for every output leaf (an optimization barrier does not stop that; it is removed before
        # fusion).
        def skip(p, *a):
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(on_view, p, *a))
        out_view = jax.lax.cond(enough, on_view, skip, p, *a)

        def assemble(p, out_view, *a):
            order = jnp.argsort(~fits, stable=True)  # the environments that fit first; the last L go on all slots
            rank = jnp.argsort(order) - n_view       # each environment's row among those L (negative: none)
            on_all = rank >= 0
            row = jnp.maximum(rank, 0)

            def part(tree):
                return jax.tree.map(lambda x: x[order[n_view:]], tree)
            out_full = full(part(p) if params_batched else p, *part(a))
            unviewed = jax.vmap(unview_one, in_axes=(p_axis, 0, 0))(p, a, out_view)

            def select(v, f):
                return jnp.where(on_all.reshape(on_all.shape + (1,) * (v.ndim - 1)), f[row], v)
            return jax.tree.map(select, unviewed, out_full)

        return jax.lax.cond(enough, assemble, lambda p, _, *a: on_tier(i + 1, p, *a), p, out_view, *a)

    return on_tier(0, params, *args)
