"""``zmerge reproduce --quick`` end to end with real SUMO: every cell, the figures, resuming, failures, bad input.

One quick run (module fixture) serves every test that needs one. It is kept small: two methods (``QUICK_METHODS``:
one with lane changes, one without; every method's training and scoring is the same code, and each is checked on
its own in tests/test_training.py, test_env.py and test_shipped_policies.py) at one PR (``--prs 0.6``: each SUMO
unit is a process of its own, started, compiled and scored, so every PR more costs a unit per method and reference
policy; more than one PR is the same loop), one seed each, 40 s in SUMO and ``TRAIN_STEPS`` of smoke training,
since what is checked is the pipeline, not a result. Its processes (this one, the interrupted run and every SUMO worker) share one JAX persistent
compilation cache in a temporary folder, so that a program compiled once (the twin's and a policy's, the same at
every PR and seed) is not compiled again in the next process; a cache changes no result (the same executable).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

import jax
import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG, ROOT  # noqa: E402
from zmerge_jax.apps.reproduce import LABELS, METHODS, MISSING, RAMP_DEMAND_METRICS, REFERENCES  # noqa: E402
from zmerge_jax.cli import main  # noqa: E402

DURATION = "40"
FIRST_SEED = "401"  # development SUMO seeds (docs/seeds.md): 5001 and up are for reported results
PRS = (0.6,)
QUICK_METHODS = tuple(m for m in METHODS if m in ("zmerge", "baseline2"))  # baseline2: test_a_failing_unit breaks it
TRAIN_STEPS = "200"  # two chunks of smoke.yaml's 100 steps: a checkpoint to score, not a learned policy
FIGURES = ("speed_over_time.png", "space_time.png", "acceleration_profiles.png", "queue_length.png", "decision_time.png")
pytestmark = pytest.mark.xdist_group("reproduce_quick")  # one worker runs the quick run once (make test: -n 2)
TIMING = ("wall_s", "decision_ms_p50", "decision_ms_p90", "step_ms_p50", "step_ms_p90")
CACHE_SETTINGS = {"jax_compilation_cache_dir": None, "jax_persistent_cache_min_compile_time_secs": 0.0,
                  "jax_persistent_cache_min_entry_size_bytes": 0}  # every program cached (None: the folder)


def quick_args(out) -> list[str]:
    return ["reproduce", "--quick", "--out", str(out), "--config", str(DEFAULT_CONFIG), "--duration", DURATION,
            "--first-sumo-seed", FIRST_SEED, "--train-config", str(ROOT / "configs" / "smoke.yaml"),
            "--train-steps", TRAIN_STEPS, "--prs", ",".join(f"{pr:g}" for pr in PRS), "--methods", ",".join(QUICK_METHODS),
            "--no-progress"]


def statuses(out) -> dict:
    return {u["name"]: u["status"] for u in json.loads((out / "results.json").read_text())["units"]}


def table_rows(table: str, heading: str) -> list[dict]:
    """The rows of the markdown table under ``heading`` in ``table.md``, as {column: cell}."""
    lines = table.split(heading + "\n", 1)[1].strip().splitlines()
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines if line.startswith("|")]
    stop = next((i for i, line in enumerate(lines) if not line.startswith("|")), len(lines))
    rows = rows[:stop]
    return [dict(zip(rows[0], r)) for r in rows[2:]]


@pytest.fixture(scope="module")
def compilation_cache(tmp_path_factory):
    """One persistent compilation cache for this module's processes (the test run's, tests/conftest.py, where
    there is one), every program cached: in this one through ``jax.config``, in the ones it starts (which
    inherit the environment) through the ``JAX_*`` variables; both put back after."""
    from jax.experimental.compilation_cache import compilation_cache

    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(tmp_path_factory.mktemp("jax_cache"))  # conftest's
    settings = {k: folder if v is None else v for k, v in CACHE_SETTINGS.items()}
    before = {k: getattr(jax.config, k) for k in settings}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in settings.items():
            mp.setenv(k.upper(), str(v))
            jax.config.update(k, v)
        compilation_cache.reset_cache()  # JAX decides at its first compile whether a cache is used
        yield folder
        for k, v in before.items():
            jax.config.update(k, v)
        compilation_cache.reset_cache()


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, compilation_cache):
    """The quick run interrupted (SIGINT) after its first unit, then finished by a rerun of the same command."""
    out = tmp_path_factory.mktemp("reproduce") / "quick"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "zmerge_jax.cli", *quick_args(out)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first = None
    for line in proc.stderr:
        if line.startswith("done   "):
            first = line.split()[1].rstrip(":")
            proc.send_signal(signal.SIGINT)
            break
    rest = proc.stderr.read()
    rc_interrupted = proc.wait(timeout=300)
    assert first is not None, rest
    rc = main(quick_args(out))
    return dict(out=out, first=first, rc_interrupted=rc_interrupted, rc=rc, stderr=rest)


def test_an_interrupted_run_finishes_the_rest_on_rerun(quick_run):
    assert quick_run["rc_interrupted"] == 130, quick_run["stderr"][-2000:]
    assert "interrupted" in quick_run["stderr"]
    st = statuses(quick_run["out"])
    assert st[quick_run["first"]] == "cached"  # kept from the interrupted run, not redone
    assert set(st.values()) == {"cached", "done"}  # the rest run by the rerun (a unit in flight may have finished)


def test_quick_run_fills_every_cell_figure_and_unit(quick_run):
    out = quick_run["out"]
    assert quick_run["rc"] == 0
    results = json.loads((out / "results.json").read_text())
    units = results["units"]
    assert len(units) == len(QUICK_METHODS) + len(PRS) * (len(QUICK_METHODS) + len(REFERENCES))
    assert all(u["status"] in ("done", "cached") and u["result"] for u in units)
    for label in QUICK_METHODS + REFERENCES:
        for pr in PRS:
            cell = results["aggregate"][label][f"{pr:g}"]
            for key in ("average_speed_mps", "ramp_success_rate_pct", "queue_accel_lane_mean", "decision_ms_p90"):
                assert cell[key]["n"] == 1, (label, pr, key)
    table = (out / "table.md").read_text()
    assert table.count("(paper ") == len(QUICK_METHODS) * len(PRS) * 3 and "n/a" not in table.split("---\n")[0]
    assert "(paper 23.28 ± 0.78; Δ" in table  # Z-Merge's efficiency at PR 60
    for name in FIGURES:
        assert (out / name).stat().st_size > 10_000, name
    # beside the success rate, in every table that has it: the ramp demand served and still waiting
    for heading, labels in (("## Effect of PRs on the performance of Z-Merge and Baselines", QUICK_METHODS),
                            ("## Reference policies on the same seeds", REFERENCES)):
        rows = table_rows(table, heading)
        assert [r["PR (%)"] for r in rows] == [f"{100 * pr:g}" for pr in PRS]
        for label in labels:
            for key, column, fmt in RAMP_DEMAND_METRICS:
                for r, pr in zip(rows, PRS):
                    mean = results["aggregate"][label][f"{pr:g}"][key]["mean"]
                    assert r[f"{LABELS[label]} {column}"] == f"{fmt.format(mean)} ± {fmt.format(0.0)}", (label, column)
    spread = table_rows(table, "(each seed's mean)")
    assert all(f"Z-Merge {column}" in spread[0] for _, column, _ in RAMP_DEMAND_METRICS)


def test_the_report_of_finished_units_is_redrawn_without_running_a_unit(quick_run, tmp_path, capsys):
    """The tables of a finished run are rewritten from its units alone (the new columns included), every unit
    folder and ``unit.json`` left as it was; a figure that old units never recorded shows as ``-``."""
    out = tmp_path / "redrawn"
    shutil.copytree(quick_run["out"], out)
    for name in ["table.md", "results.json", *FIGURES]:
        (out / name).unlink()
    old = next(p for p in (out / "units" / "sumo").iterdir() if p.name.startswith(f"keep-pr{PRS[0]:g}-"))
    record = json.loads((old / "unit.json").read_text())
    for key, _, _ in RAMP_DEMAND_METRICS:  # as a unit of code before the key existed would hold it
        del record["result"][key]
    (old / "unit.json").write_text(json.dumps(record))
    units = {p: p.read_bytes() for p in sorted((out / "units").glob("*/*/unit.json"))}
    assert main(quick_args(out)) == 0
    assert "\ndone   " not in "\n" + capsys.readouterr().err  # no unit ran
    assert set(statuses(out).values()) == {"cached"}
    assert {p: p.read_bytes() for p in sorted((out / "units").glob("*/*/unit.json"))} == units
    for name in FIGURES:
        assert (out / name).is_file(), name
    rows = table_rows((out / "table.md").read_text(), "## Reference policies on the same seeds")
    for _, column, _ in RAMP_DEMAND_METRICS:
        assert rows[0][f"keep {column}"] == MISSING  # the unit without the key
        assert rows[0][f"rule {column}"] not in (MISSING, "n/a")  # the others as before


def test_a_rerun_skips_every_unit(quick_run, capsys):
    out = quick_run["out"]
    assert main(quick_args(out)) == 0
    assert set(statuses(out).values()) == {"cached"}
    assert "already finished" in capsys.readouterr().err


def test_a_failing_unit_is_reported_and_every_other_cell_filled(quick_run, tmp_path, capsys):
    out = tmp_path / "broken"
    shutil.copytree(quick_run["out"], out)
    train = next(p for p in (out / "units" / "train").iterdir() if p.name.startswith("baseline2-"))
    for name in ("policy.msgpack", "checkpoint.msgpack"):
        (train / name).write_bytes(b"not a checkpoint")
    scored = [p for p in (out / "units" / "sumo").iterdir() if p.name.startswith("baseline2-")]
    for p in scored:
        (p / "unit.json").unlink()
    assert main(quick_args(out)) == 1
    results = json.loads((out / "results.json").read_text())
    assert sorted(f["name"] for f in results["failed"]) == sorted(p.name for p in scored)
    assert all("checkpoint" in f["error"] for f in results["failed"])
    table = (out / "table.md").read_text()
    assert table.count("FAILED") == len(scored) and "not a readable zmerge checkpoint" in table
    for label in set(QUICK_METHODS + REFERENCES) - {"baseline2"}:
        assert set(results["aggregate"][label]) == {f"{pr:g}" for pr in PRS}
    assert "baseline2" not in results["aggregate"]


def test_the_hv_row_equals_a_plain_sumo_eval(quick_run, tmp_path):
    pr = PRS[-1]
    unit = next(u for u in json.loads((quick_run["out"] / "results.json").read_text())["units"]
                if u["label"] == "hv" and u["pr"] == pr)
    out = tmp_path / "hv"
    assert main(["sumo-eval", "--policy", "keep", "--set", "env.method=hv", "--pr", str(pr), "--config",
                 str(DEFAULT_CONFIG), "--seeds", "1", "--first-seed", str(unit["sumo_seed"]), "--duration", DURATION,
                 "--out", str(out), "--no-progress"]) == 0
    plain = json.loads((out / "results.json").read_text())["per_seed"][0]
    common = sorted(set(plain) & set(unit["result"]) - set(TIMING))
    assert len(common) > 20
    assert {k: plain[k] for k in common} == {k: unit["result"][k] for k in common}


@pytest.mark.parametrize("flags, message", [
    (["--methods", "zmerge,baseline9"], "--methods: unknown method 'baseline9'; allowed: zmerge, baseline1"),
    (["--prs", "0.2,0"], "--prs: penetration rate 0.0 is outside (0, 1]"),
    (["--prs", "1.2"], "--prs: penetration rate 1.2 is outside (0, 1]"),
    (["--train-seeds", "0"], "--train-seeds must be at least 1"),
    (["--sumo-seeds", "0"], "--sumo-seeds must be at least 1"),
    (["--duration", "300"], "--duration 300 s is too short for the figures"),
])
def test_bad_input_stops_before_any_work(flags, message, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["reproduce", "--out", str(out), *flags]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_sumo_missing_names_the_extra(tmp_path):
    """libsumo made unimportable in a fresh interpreter: the command says which extra to install."""
    code = ("import sys; sys.modules['libsumo'] = None; from zmerge_jax.cli import main; "
            f"sys.exit(main(['reproduce', '--quick', '--out', {str(tmp_path / 'never')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "pip install -e '.[sumo]'" in proc.stderr



def test_training_draws_the_penetration_rate_per_environment_within_the_range():
    """``randomize.penetration_rates`` (``--train-pr range``): each draw in [lo, hi], the driver left nominal."""
    import jax
    import numpy as np

    from zmerge_jax.config import ConfigError, load_config
    from zmerge_jax.env import MergeEnv
    from zmerge_jax.training.train import randomize_params

    cfg = load_config(DEFAULT_CONFIG, ["randomize.enabled=true", "randomize.driver_spread=0.0",
                                       "randomize.penetration_rates=[0.05,0.6]"])
    _, base = MergeEnv.from_config(cfg)
    drawn = jax.vmap(lambda k: randomize_params(cfg, base, k))(jax.random.split(jax.random.PRNGKey(0), 64))
    pr = np.asarray(drawn.traffic.penetration_rate)
    assert pr.shape == (64,) and pr.min() >= 0.05 and pr.max() <= 0.6 and pr.max() - pr.min() > 0.3
    np.testing.assert_array_equal(np.asarray(drawn.driver.tau), float(base.driver.tau))
    for bad in ("[0.6,0.05]", "[0.1]", "[0.1,1.5]"):
        with pytest.raises(ConfigError, match="randomize.penetration_rates must be empty or"):
            load_config(DEFAULT_CONFIG, [f"randomize.penetration_rates={bad}"])
