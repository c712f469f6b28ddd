"""Parity with real SUMO: a scripted-leader IDM platoon from the same initial state in both simulators.

Both run SUMO's IDM equations (docs/sumo_reference.md); what may differ is floating point: zmerge computes in
float32, whose resolution near x = 1 km is 6.1e-5 m. Rounding at most that much per step for 300 steps
gives 0.018 m, so trajectories must agree within 0.02 m; a speed is the IDM of the previous state, and
float32 gap errors of that size move IDM's acceleration by under 1e-3 m/s^2 (d acc / d gap =
2 a s*^2 / g^3 < 0.5 1/s^2 at the gaps here), so speeds must agree within 1e-3 m/s. A model difference
(another IDM term, another update order, a lane-end or insertion effect) shows up as metres.
"""
from __future__ import annotations

import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from sumo_validate.parity import platoon  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402


def test_idm_platoon_with_a_scripted_leader_matches_sumo(tmp_path):
    result = platoon(load_config(DEFAULT_CONFIG), duration=30.0, settings=SumoSettings(cache_dir=str(tmp_path)))
    assert result["steps"] == 300 and result["vehicles"] == 5
    assert result["min_follower_speed_sumo"] < 11.0  # the followers really brake with the leader (25 -> 10 m/s)
    assert result["max_dx_overall_m"] < 0.02, result["max_dx_m"]
    assert result["max_dv_overall_mps"] < 1e-3, result["max_dv_mps"]
