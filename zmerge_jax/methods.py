"""The paper's methods as configuration: one environment, different masks (docs/environment.md, Methods; docs/paper_departures.md).

| method | actions | longitudinal | lateral | RSU numbers | where agents act |
|---|---|---|---|---|---|
| zmerge | left, right, accelerate, gap, keep | agent | agent | yes | everywhere |
| baseline1 | left, right, keep | IDM | agent | yes | everywhere |
| baseline2 | gap, keep | IDM with the agent's gap | HV lane-change model | yes | everywhere |
| baseline3 | left, right, gap, keep | IDM with the agent's gap | agent | no | merging zone only; elsewhere the AV drives as an HV |
| hv | none | IDM | HV model | - | nowhere (AVs drive as HVs) |
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

LEFT, RIGHT, ACCELERATE, GAP, KEEP = 0, 1, 2, 3, 4
NUM_ACTIONS = 5
ACTION_NAMES = ("left", "right", "accelerate", "gap", "keep")


class MethodSpec(NamedTuple):
    name: str
    actions: tuple          # allowed discrete actions
    lateral_by_agent: bool  # agents choose lane changes (the HV model makes none for them)
    rsu_visible: bool
    merging_zone_only: bool
    has_agents: bool

    @property
    def action_mask(self):
        """(5,) bool mask of the allowed discrete actions."""
        return jnp.array([k in self.actions for k in range(NUM_ACTIONS)])


METHODS = {
    "zmerge": MethodSpec("zmerge", (LEFT, RIGHT, ACCELERATE, GAP, KEEP), True, True, False, True),
    "baseline1": MethodSpec("baseline1", (LEFT, RIGHT, KEEP), True, True, False, True),
    "baseline2": MethodSpec("baseline2", (GAP, KEEP), False, True, False, True),
    "baseline3": MethodSpec("baseline3", (LEFT, RIGHT, GAP, KEEP), True, False, True, True),
    "hv": MethodSpec("hv", (KEEP,), False, True, False, False),
}


def method_spec(name: str) -> MethodSpec:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed: {', '.join(METHODS)}")
    return METHODS[name]
