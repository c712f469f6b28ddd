"""LC2013's lane-end behaviour against real SUMO: the scripted merge scenes of ``sumo_validate.scenes``.

Each scene (one merger, a scripted lane-1 stream) runs in both simulators; the fast model must pick the same
gap, stop or not as SUMO does, and merge within 5 m of SUMO's position (docs/sim2sim.md section 6). The
strategic model's pieces are checked on their own against SUMO's formulas.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.dynamics import strategic  # noqa: E402
from zmerge_jax.types import make_params  # noqa: E402
from sumo_validate import scenes  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402

# the scenes whose outcome turns on the new model: a stop at the dead end and a follower that lets the
# standing merger in; a merger that waits for the whole stream; one that falls behind a leader; a slow queue
KEY_SCENES = ("fast-tight", "standing-mid", "mid-slow-merger", "standing-jam", "slow-fast-merger")


@pytest.fixture(scope="module")
def scene_results(tmp_path_factory):
    settings = SumoSettings(cache_dir=str(tmp_path_factory.mktemp("sumo_cache")))
    return scenes.run(DEFAULT_CONFIG, settings=settings)


def test_merge_scenes_agree_with_sumo(scene_results):
    rows = {r["scene"]["name"]: r for r in scene_results["scenes"]}
    assert scene_results["total"] == len(scenes.SCENES) >= 12
    assert scene_results["agree"] >= 12, scenes.report(scene_results)
    for name in KEY_SCENES:
        assert rows[name]["agree"], scenes.report(scene_results)
    # the scenes cover what the issue asks for: stops and no stops, merges into the first gap and later ones
    assert any(r["sumo"]["stopped"] for r in rows.values()) and any(not r["sumo"]["stopped"] for r in rows.values())
    assert len({r["sumo"]["gap"] for r in rows.values()}) >= 3
    for r in rows.values():
        if r["sumo"]["merged"] and r["zmerge"]["merged"]:
            assert r["merge_dx"] <= scenes.MERGE_X_TOLERANCE


def test_an_ample_gap_can_end_at_the_dead_end_in_both_simulators(tmp_path):
    """Two scenes of the development family (docs/sim2sim.md 6.7): a 75 m gap with the merger near its leader, and
    a 65 m gap in a stream 3 m/s faster than the merger near its follower: in SUMO, and the same in the fast model,
    the merger rides to the dead end and stops, its follower braking with it, then merges into that gap."""
    names = ["sweep-u25-g75-m25-p0.6", "sweep-u28-g65-m25-p0.6"]
    res = scenes.run(DEFAULT_CONFIG, names=names, settings=SumoSettings(cache_dir=str(tmp_path)), family=scenes.SWEEP)
    assert len({s.name for s in scenes.SWEEP}) == len(scenes.SWEEP) == 36 and res["total"] == 2
    for r in res["scenes"]:
        assert r["sumo"]["stopped"] and r["sumo"]["merged"] and r["sumo"]["gap"] == 2, scenes.report(res)
        assert r["agree"], scenes.report(res)


def test_a_queue_at_the_dead_end_waits_for_a_fast_stream_and_then_discharges(tmp_path):
    """The queue family (docs/sim2sim.md 6.9): six vehicles standing at the dead end beside a 24 m/s stream with
    55 m gaps. In both simulators no stream vehicle brakes for them, and all six get into lane 1 only once the
    stream has passed; then the queue gets in in the same order in both (the front one into the same gap) and the
    last of it within 2 s of SUMO's. The order failed before 6.10 (the front one got in last, 10.5 s after SUMO's):
    a merger planned against the lane-1 leader beyond the queue-mate that had just got in ahead of it, and an
    own advice below vMin hid the other one (docs/sim2sim.md 6.10)."""
    res = scenes.run(DEFAULT_CONFIG, names=["queue-u24-g55"], settings=SumoSettings(cache_dir=str(tmp_path)),
                     family=scenes.QUEUE)
    (r,) = res["scenes"]
    cfg = scenes.scene_config(load_config(DEFAULT_CONFIG))
    x, v, lane, active = scenes.run_zmerge([s for s in scenes.QUEUE if s.name == "queue-u24-g55"], cfg)["queue-u24-g55"]
    stream = slice(1, 10)
    passed = float(np.argmax((x[:, stream] > cfg.road.accel_lane_end).all(axis=1)) * cfg.sim.step_length)
    for side in ("sumo", "zmerge"):
        o = r[side]
        assert o["queue_in"] == 6 and o["merged"] and o["stopped"], scenes.report(res)
        assert o["gap"] >= 9, scenes.report(res)          # the whole stream ahead of the front vehicle
    assert v[:, stream][active[:, stream]].min() >= 24.0 - 1e-3   # nobody in the stream braked
    assert r["zmerge"]["merge_t"] > passed and r["sumo"]["merge_t"] > passed
    assert r["agree"] and r["zmerge"]["gap"] == r["sumo"]["gap"], scenes.report(res)
    assert abs(r["zmerge"]["queue_last_t"] - r["sumo"]["queue_last_t"]) <= 2.0, scenes.report(res)


def test_queue_scene_validation():
    with pytest.raises(ValueError, match="queue"):
        scenes.Scene("bad", 10.0, 20.0, 5.0, queue=2)    # a queue needs a standing merger
    with pytest.raises(ValueError, match="queue"):
        scenes.Scene("bad", 10.0, 20.0, 0.0, count=12, queue=5)


def test_scenes_vmapped_equal_one_at_a_time():
    cfg = scenes.scene_config(load_config(DEFAULT_CONFIG))
    pick = [s for s in scenes.SCENES if s.name in ("standing-jam", "mid-tight")]
    both = scenes.run_zmerge(pick, cfg)
    alone = scenes.run_zmerge(pick[:1], cfg)
    for a, b in zip(both[pick[0].name], alone[pick[0].name]):
        np.testing.assert_array_equal(a, b)


def test_scene_validation_names_the_field():
    with pytest.raises(ValueError, match="phase"):
        dataclasses.replace(scenes.SCENES[0], phase=1.5)


def test_lookahead_speed_rises_at_once_and_decays_slowly():
    la = strategic.update_lookahead(jnp.asarray([10.0, 10.0]), jnp.asarray([12.0, 0.0]), 0.1)
    np.testing.assert_allclose(np.asarray(la), [12.0, 9.9], rtol=1e-6)  # memory 1 - 0.1 x 0.1


def test_brake_gap_is_sumos_stepwise_sum():
    d = make_params(load_config(DEFAULT_CONFIG)).driver
    v, dt, b = 10.0, 0.1, 4.5
    speeds, s = [], v
    while s - b * dt > 0:   # Euler: the distance of each braking step, then v x tau
        s -= b * dt
        speeds.append(s)
    assert float(strategic.brake_gap(d, jnp.asarray(v), dt)) == pytest.approx(dt * sum(speeds) + v * float(d.tau),
                                                                              rel=1e-4)
