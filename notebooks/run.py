"""Execute the notebooks headless at full settings (they write docs/sim2sim/); executed copies go to
results/notebooks/.

    python notebooks/run.py [01_traffic_gap.ipynb 02_policy_transfer.ipynb]
    ZMERGE_NOTEBOOK_SMALL=1 python notebooks/run.py     # the tests' small settings
    ZMERGE_TRAIN_MISSING=1 python notebooks/run.py 02_policy_transfer.ipynb   # train missing policies first
"""
import sys
import time
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "results" / "notebooks"


def main(names) -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for name in names or sorted(p.name for p in HERE.glob("[0-9]*.ipynb")):
        t0 = time.perf_counter()
        nb = nbformat.read(HERE / name, as_version=4)
        try:
            nbclient.NotebookClient(nb, timeout=None, kernel_name="python3",
                                    resources={"metadata": {"path": str(HERE)}}).execute()
        finally:
            nbformat.write(nb, OUT / name)  # what ran, with its outputs (and the error, if one stopped it)
        print(f"{name}: executed in {time.perf_counter() - t0:.0f} s -> {OUT / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
