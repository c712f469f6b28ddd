"""The notebooks execute headless from the repository on small settings (``ZMERGE_NOTEBOOK_SMALL=1``), with
real SUMO, and write their tables and figures."""
import os

import nbclient
import nbformat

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


def test_policy_transfer_notebook(tmp_path):
    nb = execute("02_policy_transfer.ipynb", tmp_path)
    assert not outputs(nb, "error")
    table = (tmp_path / "policy_transfer.md").read_text()
    assert "zmerge randomised" in table and "ramp success" in table
    assert (tmp_path / "policy_transfer.png").stat().st_size > 0
    assert (tmp_path / "runs" / "fast-zmerge-rand" / "policy.msgpack").is_file()
