"""``sumo_validate.ramp_fates``: each ramp vehicle's fate read off a record (synthetic records, no simulator)."""
import numpy as np

from sumo_validate.ramp_fates import FIELDS, fate_summary, run_summary, vehicle_fates

MERGE_START = 200.0


def _record(steps, slots):
    rec = {f: np.zeros((steps, slots), np.float64 if f in ("x", "v") else (np.int32 if f == "lane" else bool))
           for f in FIELDS}
    return rec


def _put(rec, slot, start, xs, lanes, v=20.0, av=False, ramp=True, stopped_from=None):
    for k, (x, lane) in enumerate(zip(xs, lanes)):
        t = start + k
        rec["active"][t, slot], rec["x"][t, slot], rec["lane"][t, slot] = True, x, lane
        rec["v"][t, slot], rec["is_av"][t, slot], rec["from_ramp"][t, slot] = v, av, ramp
        rec["stopped"][t, slot] = stopped_from is not None and t >= stopped_from


def test_fates_tell_merged_stopped_removed_and_open_vehicles_apart():
    rec = _record(8, 5)
    _put(rec, 0, 0, (190, 201, 212, 223), (0, 0, 0, 1))                     # an HV that merges at x 223
    _put(rec, 1, 0, (250, 290, 299, 299, 299, 299, 299, 299), (0,) * 8, v=0.5, av=True, stopped_from=2)  # stops, stays
    _put(rec, 2, 1, (205, 215), (0, 0), av=True)                             # removed on lane 0 at step 3
    _put(rec, 3, 5, (180, 195, 210), (0, 0, 0))                              # still driving at the end: unresolved
    _put(rec, 4, 0, (100, 120, 140), (1, 1, 1), ramp=False)                  # a mainline vehicle: no ramp vehicle
    _put(rec, 0, 5, (150, 170, 190), (0, 0, 0), av=True)                     # slot 0 refilled: a vehicle of its own
    fates = vehicle_fates(rec, MERGE_START)
    assert len(fates) == 5
    merged, refill, stopper, removed, open_ = fates                          # slot order, then time
    assert merged["merged"] and not merged["stopped"] and merged["merge_x"] == 223 and merged["speed_at_mp"] == 20
    assert stopper["stopped"] and not stopper["open"] and stopper["stop_step"] == 2
    assert removed["removed"] and not removed["merged"] and not removed["open"]
    assert open_["open"] and not open_["removed"]
    assert refill["open"] and np.isnan(refill["speed_at_mp"])               # never reached the merging point
    groups = fate_summary(fates)
    assert groups["HV"]["vehicles"] == 2 and groups["HV"]["resolved"] == 1 and groups["HV"]["success_pct"] == 100
    assert groups["AV"]["vehicles"] == 3 and groups["AV"]["resolved"] == 2 and groups["AV"]["success_pct"] == 0
    assert np.isclose(groups["AV"]["stopped_pct"], 100 / 3) and np.isclose(groups["AV"]["removed_pct"], 100 / 3)
    run = run_summary(fates, 0.1)
    assert run["resolved"] == 3 and np.isclose(run["success_pct"], 100 / 3)
    assert run["first_stopper"] == "AV" and run["first_stop_s"] == 0.2
