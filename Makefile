# zmerge: `make demo` and `make test` create .venv when missing and install into it.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
DEMO_ENVS  ?= 256
DEMO_STEPS ?= 3000
# what make demo scores in SUMO, e.g. make demo DEMO_SUMO="--checkpoint runs/NAME"
DEMO_SUMO  ?= --policy rule

.PHONY: install test demo bench lint clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e ".[dev,sumo,pettingzoo]"
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q -n 2 tests

demo: install
	$(VENV)/bin/zmerge simulate --config configs/default.yaml --envs $(DEMO_ENVS) --steps $(DEMO_STEPS) --plot results/demo
	$(VENV)/bin/zmerge sumo-eval $(DEMO_SUMO) --seeds 2 --duration 120 --out results/demo/sumo

lint: install
	$(VENV)/bin/ruff check --select F,E9 zmerge_jax sumo_validate tests benchmarks

bench: install
	$(PY) benchmarks/sim_throughput.py
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/sumo_throughput.py

clean:
	rm -rf $(VENV) results .pytest_cache
