"""The twin's per-seed results against values recorded with the per-vehicle getter code path (commit in the
reference file), so that the faster reading (libsumo subscriptions, one compiled call per step) is shown to
change no result.

The reference, ``tests/data/twin_reference.json``, holds for each case every figure of the seed's summary (except
wall times and latencies) and a digest of its per-step series. It was written by this module run as a script
(``python tests/test_twin_results.py --write``) at the commit it names, before the twin's reading changed; run at
a later commit it rewrites the file, which is only right when a result is meant to change.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "twin_reference.json"
DURATION_S = 40.0
CASES = {  # name -> (policy, overrides, SUMO seed); development seeds (docs/seeds.md)
    "rule_zmerge_pr06": ("rule", ("traffic.penetration_rate=0.6",), 11),
    "random_zmerge_pr06": ("random", ("traffic.penetration_rate=0.6",), 12),
    "random_baseline3_pr04": ("random", ("traffic.penetration_rate=0.4", "env.method=baseline3"), 13),
}
COMMON = ("traffic.max_vehicles=64",)
SUMMARY_RTOL = 1e-12  # relative: float64 rounding of a ratio, nothing more
TIMING = ("decision_ms", "step_ms", "wall_s")  # prefixes of what is measured, not computed


def run_case(name: str, cache_dir: str, keys=None) -> dict:
    """The case's summary and series digest; ``keys``: the series to digest (default: all of them), so that
    a series added since the reference was recorded leaves the comparison of the others intact."""
    from sumo_validate.evaluate import run_seed

    spec, seed = case_spec(name, cache_dir), CASES[name][2]
    result = run_seed(spec, seed)
    summary = {k: v for k, v in result["summary"].items() if not k.startswith(TIMING)}
    return dict(summary=summary, **digest(result["series"], keys))


def case_spec(name: str, cache_dir: str):
    from sumo_validate.evaluate import EvalSpec
    from sumo_validate.settings import SumoSettings

    policy, overrides, _ = CASES[name]
    return EvalSpec(config=str(ROOT / "configs" / "default.yaml"), overrides=COMMON + overrides, policy=policy,
                    duration=DURATION_S, settings=SumoSettings(cache_dir=cache_dir))


def digest(series: dict, keys=None) -> dict:
    """The series' (all but the timings, or ``keys``) sha256 over every step, their names and their sums."""
    series = {k: v for k, v in series.items() if not k.startswith(TIMING) and (keys is None or k in keys)}
    sha = hashlib.sha256()
    for k in sorted(series):
        sha.update(k.encode() + np.asarray(series[k], np.float64).tobytes())
    return dict(series_sha256=sha.hexdigest(), series_keys=sorted(series),
                series_sums={k: float(np.sum(series[k])) for k in sorted(series)})


@pytest.mark.parametrize("name", list(CASES))
def test_per_seed_results_are_those_of_the_getter_code_path(name, tmp_path_factory):
    pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")
    expected = json.loads(REFERENCE.read_text())["cases"][name]
    got = run_case(name, str(tmp_path_factory.getbasetemp() / "sumo_cache"), keys=set(expected["series_keys"]))
    assert got["series_keys"] == expected["series_keys"]  # every recorded series is still there
    for key, value in expected["summary"].items():  # readable first: which figure moved
        both_nan = isinstance(value, float) and np.isnan(value) and np.isnan(got["summary"][key])
        # summary figures are ratios of the series' sums, which are exact below; the shared
        # metrics.summarize_agents forms some in another order, so they may differ in the last bit
        if isinstance(value, float) and not both_nan:
            assert got["summary"][key] == pytest.approx(value, rel=SUMMARY_RTOL, abs=0), key
        else:
            assert both_nan or got["summary"][key] == value, key
    for key, value in expected["series_sums"].items():
        assert got["series_sums"][key] == value, key
    assert got["series_sha256"] == expected["series_sha256"]  # and every step of every series


def test_the_step_api_gives_the_results_of_run_seeds_loop(tmp_path_factory):
    """``SumoMergeEnv.step`` with a ``HybridAction`` (its own profiling call, the metrics as a dict per step) steps
    as ``run_seed``'s loop does (the policy and the profiling as one program, ``decider``, and ``advance``)."""
    pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")
    import jax

    from sumo_validate.env import SumoMergeEnv
    from sumo_validate.evaluate import resolve, step_keys

    name = "random_baseline3_pr04"  # actions of every kind, agents that come and go
    expected = json.loads(REFERENCE.read_text())["cases"][name]
    spec, seed = case_spec(name, str(tmp_path_factory.getbasetemp() / "sumo_cache")), CASES[name][2]
    cfg, policy = resolve(spec)
    rows = []
    with SumoMergeEnv(cfg, spec.settings, spec.duration) as twin:
        obs, state = twin.reset(seed)
        decide = jax.jit(policy)
        for key_policy, key_step in step_keys(jax.random.PRNGKey(seed), twin.num_steps):
            obs, state, _, _, info = twin.step(key_step, decide(key_policy, obs, state, twin.params))
            rows.append(info["metrics"])
    series = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    assert digest(series, set(expected["series_keys"])) == {k: expected[k] for k in
                                                            ("series_sha256", "series_keys", "series_sums")}


def test_the_after_step_on_slot_views_gives_the_all_slot_programs_outputs(tmp_path_factory):
    """Every step's after-step call, made on the smallest view that holds every vehicle before and after the step
    (``batching.after_sim_step_on_view``), returns bit for bit what the program on all slots and those on the
    larger views return: observation, next state (neighbours, channel), reward, done, reward terms, events and
    the metrics row. The default 128 slots, a development seed."""
    pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")
    import jax

    from sumo_validate.env import SumoMergeEnv
    from sumo_validate.evaluate import EvalSpec, resolve, step_keys
    from sumo_validate.settings import SumoSettings

    spec = EvalSpec(config=str(ROOT / "configs" / "default.yaml"), overrides=("traffic.penetration_rate=0.6",),
                    policy="rule", duration=30.0,
                    settings=SumoSettings(cache_dir=str(tmp_path_factory.getbasetemp() / "sumo_cache")))
    cfg, policy = resolve(spec)
    calls = {}
    with SumoMergeEnv(cfg, spec.settings, spec.duration) as twin:
        assert twin.view_tiers == (32, 48) and twin.num_slots == 128
        after = twin._after

        def on_every_fitting_view(*args, view_slots=None):
            out = after(*args, view_slots=view_slots)
            calls[view_slots] = calls.get(view_slots, 0) + 1
            if view_slots is not None:
                for other in [k for k in twin.view_tiers if k > view_slots] + [None]:
                    for got, want in zip(jax.tree_util.tree_leaves(out),
                                         jax.tree_util.tree_leaves(after(*args, view_slots=other))):
                        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
            return out
        twin._after = on_every_fitting_view
        obs, _ = twin.reset(7)
        decide = twin.decider(policy)
        for key_policy, key_step in step_keys(jax.random.PRNGKey(7), twin.num_steps):
            obs, _ = twin.advance(key_step, decide(twin.packed_state, key_policy, obs))
    assert calls.get(32, 0) > 0.9 * twin.num_steps  # most steps ran on the smallest view, each checked


def test_a_sumo_eval_worker_on_one_core_gives_the_same_results(tmp_path):
    """``run_seeds``' local worker (its own process, pinned to one core: ``SumoSettings.pin_cpu``) gives the
    reference results too."""
    pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")
    from sumo_validate.evaluate import run_seeds

    name = "rule_zmerge_pr06"
    expected = json.loads(REFERENCE.read_text())["cases"][name]
    spec, seed = case_spec(name, str(tmp_path / "sumo_cache")), CASES[name][2]
    assert spec.settings.pin_cpu
    results = run_seeds(spec, [seed], tmp_path / "out", workers=1, show_progress=False)
    assert results["finished"] == [seed], results["failed"]
    got = results["per_seed"][0]
    for key, value in expected["summary"].items():
        if isinstance(value, float) and np.isnan(value):
            assert np.isnan(got[key]), key
        elif isinstance(value, float):
            assert got[key] == pytest.approx(value, rel=SUMMARY_RTOL, abs=0), key
        else:
            assert got[key] == value, key


def main() -> int:
    import tempfile

    if "--write" not in sys.argv:
        print(__doc__)
        return 2
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "sumo_validate", "zmerge_jax"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as cache:
        cases = {name: run_case(name, cache) for name in CASES}
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    REFERENCE.write_text(json.dumps(dict(commit=commit, uncommitted_changes=bool(dirty), duration_s=DURATION_S,
                                         cases=cases), indent=1, default=float) + "\n")
    print(f"wrote {REFERENCE} at {commit}{' (with uncommitted changes)' if dirty else ''}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
