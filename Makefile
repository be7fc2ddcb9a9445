# uva_jax: `make test` and `make demo` work on a fresh machine (they create .venv themselves).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat constraints.txt setup.cfg | sha1sum | cut -c1-12)
PYTEST_ARGS ?=

.PHONY: install test test-floor lint demo lock clean

$(STAMP): constraints.txt setup.cfg
	@test -x $(PY) || $$(.ci/find_python.sh) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel
	$(PY) -m pip install -q -c constraints.txt -e ".[sim,data,test]"
	@rm -f $(VENV)/.installed-*; touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check uva_jax configs launch data_pipelines tests benchmarks docs
	$(VENV)/bin/ruff format --check uva_jax configs launch data_pipelines tests benchmarks docs

test: $(STAMP)
	@set +e; $(PY) -m pytest -q -n 2 --dist loadfile --durations=40 $(PYTEST_ARGS) tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; exit 0; fi; exit $$rc

# The oldest versions we support: the GPU device image's (jax 0.11.2). Same pins otherwise.
FLOOR_PINS := jax==0.11.2 jaxlib==0.11.2 flax==0.12.10 optax==0.2.8 orbax-checkpoint==0.12.4
FLOOR_VENV := .venv-floor
test-floor:
	@test -x $(FLOOR_VENV)/bin/python || $$(.ci/find_python.sh) -m venv $(FLOOR_VENV)
	cp constraints.txt $(FLOOR_VENV)/constraints.txt
	for pin in $(FLOOR_PINS); do sed -i "s/^$${pin%%==*}==.*/$$pin/" $(FLOOR_VENV)/constraints.txt; done
	$(FLOOR_VENV)/bin/python -m pip install -q -c $(FLOOR_VENV)/constraints.txt -e ".[sim,data,test]"
	$(FLOOR_VENV)/bin/python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__)"
	$(FLOOR_VENV)/bin/python -m pytest -q -n 2 --dist loadfile $(PYTEST_ARGS) tests

demo: $(STAMP)
	$(PY) -m uva_jax.cli.demo --out demo_out

lock: $(STAMP)
	(echo "# Pinned versions of every package in the test/dev environment (Python 3.12, CPU)."; \
	 echo "# Regenerate: make lock"; $(PY) -m pip freeze --exclude-editable | grep -v '^uva') > constraints.txt

clean:
	rm -rf $(VENV) $(FLOOR_VENV) .pytest_cache demo_out
