"""The notebooks execute headless from the repository on small settings (``ZMERGE_NOTEBOOK_SMALL=1``), with
real SUMO, and write their tables and figures."""
import os

import nbclient
import nbformat
import numpy as np

from tests.conftest import ROOT


def execute(name: str, out) -> "nbformat.NotebookNode":
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    env = dict(ZMERGE_NOTEBOOK_SMALL="1", ZMERGE_NOTEBOOK_OUT=str(out))
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits the environment
    try:
        nbclient.NotebookClient(nb, timeout=1200, kernel_name="python3",
                                resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return nb


def table_rows(md: str) -> list[list[str]]:
    """The cells of every body row of the Markdown tables in ``md``."""
    rows = [[c.strip() for c in line.strip()[2:-2].split(" | ")] for line in md.splitlines()  # labels hold |a|
            if line.startswith("|") and not line.startswith("|---")]
    return [r for r in rows if r[0] not in ("demand", "policy")]


def mean_of(cell: str) -> float:
    """``12.3 +- 0.4`` or ``12.3`` -> 12.3."""
    return float(cell.split("+-")[0])


def check_numbers(rows, value_columns, gap_pairs, sign):
    """Every value of a row is a finite number in the range of its metric, and every gap column is
    ``sign x (value - SUMO)`` to the table's rounding (a gap computed from other numbers would not be)."""
    ranges = {"mean speed": (0.0, 32.0), "ramp success": (0.0, 100.0), "outflow": (0.0, 20000.0),
              "collisions": (0.0, 100.0)}
    assert rows
    for r in rows:
        metric = r[1]
        values = [mean_of(r[i]) for i in value_columns]
        assert all(np.isfinite(values)), r
        for name, (lo, hi) in ranges.items():
            if metric.startswith(name) or name in metric:
                assert all(lo <= v <= hi for v in values), r
        for value_col, sumo_col, gap_col in gap_pairs:
            decimals = len(r[gap_col].split(".")[1]) if "." in r[gap_col] else 0
            expected = sign * (mean_of(r[value_col]) - mean_of(r[sumo_col]))
            assert abs(float(r[gap_col]) - expected) <= 1.5 * 10.0 ** -decimals + 1e-9, r


def outputs(nb, kind):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == kind]


def test_traffic_gap_notebook(tmp_path):
    nb = execute("01_traffic_gap.ipynb", tmp_path)
    assert not outputs(nb, "error")
    for f in ("traffic_gaps.md", "traffic_gap_by_demand.png", "merge_positions.png", "speed_over_time.png",
              "space_time_side_by_side.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    table = (tmp_path / "traffic_gaps.md").read_text()
    assert "### PR 0 " in table and "ramp success" in table and "| x1 |" in table
    # | demand | metric | SUMO (mean +- std) | zmerge | gap | calibrated | gap |: gap = zmerge - SUMO
    check_numbers(table_rows(table), (2, 3, 5), ((3, 2, 4), (5, 2, 6)), sign=1.0)


def test_policy_transfer_notebook(tmp_path):
    nb = execute("02_policy_transfer.ipynb", tmp_path)
    assert not outputs(nb, "error")
    table = (tmp_path / "policy_transfer.md").read_text()
    assert "zmerge randomised" in table and "ramp success" in table
    # | policy | metric | fast | fast calibrated | SUMO | gap vs fast | gap vs fast calibrated |: gap = SUMO - fast
    check_numbers(table_rows(table), (2, 3, 4), ((2, 4, 5), (3, 4, 6)), sign=-1.0)
    assert (tmp_path / "policy_transfer.png").stat().st_size > 0
    assert (tmp_path / "runs" / "fast-zmerge-rand" / "policy.msgpack").is_file()
