# zmerge: `make demo` and `make test` create .venv when missing and install into it.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
# constraints.txt pins the jax/jaxlib/flax/optax/chex the tests ran on; a change to it or to pyproject.toml reinstalls
STAMP   = $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)
DEMO_ENVS  ?= 256
DEMO_STEPS ?= 3000
DEMO_MINUTES ?= 10
DEMO_RUN   ?= results/demo-run
# what make demo scores in SUMO (default: the run just trained), e.g. DEMO_SUMO="--policy rule"
DEMO_SUMO  ?= --checkpoint $(DEMO_RUN)

.PHONY: install test demo bench lint clean notebooks ship

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml constraints.txt | $(PY)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev,sumo,pettingzoo,render]"
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=25 tests

# The fast simulator on the paper's scenario, then zmerge trained for DEMO_MINUTES (configs/fast.yaml; an
# interrupted demo resumes its run) and scored beside the keep and rule policies.
demo: install
	$(VENV)/bin/zmerge simulate --config configs/default.yaml --envs $(DEMO_ENVS) --steps $(DEMO_STEPS) --plot results/demo
	$(VENV)/bin/zmerge train --config configs/fast.yaml --out $(DEMO_RUN) --max-minutes $(DEMO_MINUTES) \
		$(if $(wildcard $(DEMO_RUN)/checkpoint.msgpack),--resume)
	$(VENV)/bin/zmerge eval --checkpoint $(DEMO_RUN)
	$(VENV)/bin/zmerge sumo-eval $(DEMO_SUMO) --seeds 2 --duration 120 --out results/demo/sumo

# A trained run into policies/NAME (only what loading needs) with its card: make ship RUN=runs/NAME NAME=zmerge SUMO=DIR
ship: install
	$(VENV)/bin/zmerge ship $(RUN) $(if $(NAME),--name $(NAME)) $(foreach d,$(SUMO),--sumo $(d))

# The sim-to-sim notebooks at full settings (figures and tables into docs/sim2sim/): measured 16 + 27 min on a
# shared 2-core machine, with the 16 policies of notebook 02 already trained (runs/fast-*)
notebooks: install
	$(PY) notebooks/run.py

lint: install
	$(VENV)/bin/ruff check --select F,E9 zmerge_jax sumo_validate tests benchmarks tools

bench: install
	$(PY) benchmarks/sim_throughput.py
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/sumo_throughput.py

clean:
	rm -rf $(VENV) results .pytest_cache
