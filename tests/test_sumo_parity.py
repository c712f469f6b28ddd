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


def test_krauss_platoon_at_sigma_0_matches_sumo(tmp_path):
    """SUMO's default Krauss without dawdling: the same float32 tolerances as IDM."""
    cfg = load_config(DEFAULT_CONFIG, ["driver.model=krauss", "driver.sigma=0.0"])
    result = platoon(cfg, duration=30.0, settings=SumoSettings(cache_dir=str(tmp_path)))
    assert result["min_follower_speed_sumo"] < 11.0
    assert result["max_dx_overall_m"] < 0.02, result["max_dx_m"]
    assert result["max_dv_overall_mps"] < 1e-3, result["max_dv_mps"]


def test_krauss_dawdling_at_sumo_default_sigma_matches_in_distribution(tmp_path):
    """sigma 0.5 (SUMO's default): 20 SUMO seeds beside 20 dawdling keys. Per follower, the final position and
    the mean speed over the run must not be told apart by a two-sample Kolmogorov-Smirnov test at the 1 %
    level (8 tests: a false alarm with probability < 8 %), their means must agree within 3 standard errors, and
    dawdling must be visible (every follower ends > 0.2 m behind its sigma-0 position, > 3 run-to-run stds)."""
    from sumo_validate.parity import platoon_dawdling
    cfg = load_config(DEFAULT_CONFIG, ["driver.model=krauss"])
    result = platoon_dawdling(cfg, seeds=20, settings=SumoSettings(cache_dir=str(tmp_path)))
    assert result["sigma"] == 0.5 and len(result["followers"]) == 4
    for row in result["followers"]:
        for name in ("final_x", "mean_speed"):
            assert row[f"{name}_p"] > 0.01, row
            se = (row[f"{name}_sumo_std"] ** 2 / 20 + row[f"{name}_zmerge_std"] ** 2 / 20) ** 0.5
            assert abs(row[f"{name}_sumo_mean"] - row[f"{name}_zmerge_mean"]) < 3 * se, row
        assert row["final_x_lag_behind_sigma0_m"] > max(0.2, 3 * row["final_x_sumo_std"]), row


@pytest.mark.parametrize("model, depart", [("idm", "max"), ("idm", "desired"), ("krauss", "max"),
                                           ("krauss", "desired")])
def test_insertion_rule_and_inflow_match_sumo(tmp_path, model, depart):
    """Of the insertions SUMO made in 60 s of the default demand (PR 0), at least 99 % are allowed by the fast
    simulator's rule on the same tail (gap from where SUMO puts the new front) and at least 95 % get SUMO's speed
    within 0.01 m/s (float32 near a small gap behind a fast tail moves the IDM speed by more), and at least 99 %
    of the steps SUMO held a lane's waiting vehicles back the rule holds them too. "desired" inserts at the desired speed only, in both. In
    distribution (1 SUMO seed, 8 fast-simulator roads) the smallest insertion gap agrees within 0.5 m and, for
    IDM, the median inserted speed within 1 m/s and the inflow within 10 % (the fast simulator's Krauss traffic
    around the entry is not calibrated: docs/reproduction.md, Traffic regime)."""
    from sumo_validate.parity import insertion
    cfg = load_config(DEFAULT_CONFIG, [f"driver.model={model}", f"traffic.depart_speed={depart}"])
    result = insertion(cfg, seeds=1, envs=8, duration=60.0, settings=SumoSettings(cache_dir=str(tmp_path)))
    ev, sumo, fast = result["events"], result["sumo"], result["zmerge"]
    assert ev["sumo_insertions"] > 50 and ev["sumo_holds"] > 50, ev  # both kinds of event really happen
    assert ev["allowed_share"] >= 0.99 and ev["within_001_share"] >= 0.95, ev
    assert ev["held_share"] >= 0.99, ev
    if depart == "desired":
        assert sumo["at_desired_share"] == 1.0 and fast["at_desired_share"] == 1.0
    else:
        assert sumo["speed_min"] < 5.0  # the backlog makes SUMO insert below the desired speed
    assert abs(sumo["gap_min"] - fast["gap_min"]) < 0.5, (sumo, fast)
    if model == "idm":
        assert abs(sumo["speed_quartiles"][1] - fast["speed_quartiles"][1]) < 1.0, (sumo, fast)
        assert abs(sumo["inflow_veh_per_h"] / fast["inflow_veh_per_h"] - 1.0) < 0.10, (sumo, fast)


def test_av_acceleration_cap_is_the_same_in_both_simulators(tmp_path):
    """agent.cap_idm_accel with agent.accel_max 2.0 < driver.accel 2.6: the AV followers of the platoon (1 and 3; not driven by an agent,
    their own IDM drives them) accelerate at most types.av_accel = 2.0 m/s^2 in both simulators, and close to
    it: the leader pulls away at 6 m/s^2 (follower 1 as an HV reaches 2.49 m/s^2 there, measured); the
    trajectories agree within the platoon's float32 tolerances."""
    cfg = load_config(DEFAULT_CONFIG, ["agent.accel_max=2.0", "agent.cap_idm_accel=true"])
    result = platoon(cfg, duration=20.0, settings=SumoSettings(cache_dir=str(tmp_path)), av_followers=True,
                     reaccel=6.0)
    assert result["is_av"] == [False, True, False, True, False]
    assert result["max_dx_overall_m"] < 0.02, result["max_dx_m"]
    assert result["max_dv_overall_mps"] < 1e-3, result["max_dv_mps"]
    for sim in ("sumo", "zmerge"):
        top_av = max(a for a, is_av in zip(result[f"max_accel_{sim}"], result["is_av"]) if is_av)
        assert 1.9 < top_av <= 2.0 + 1e-3, (sim, result[f"max_accel_{sim}"])
