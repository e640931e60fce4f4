# egp_jax: every target that runs Python depends on `setup`, which (re)builds .venv from
# requirements.txt when it is missing or older than requirements.txt.
PY := .venv/bin/python
DATA ?= data/synth
RUN ?= runs/synth
SPLIT ?= val_unseen
CONFIG ?= synth

.PHONY: setup test test-all train eval data bench clean-venv

setup: .venv/.stamp

.venv/.stamp: requirements.txt pyproject.toml
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

# pytest exits 5 when it collects no test; that is a failure here, as any non-zero code is.
# The suite runs in TEST_WORKERS processes (pytest-xdist), one test file per process at a time,
# so that a file's module fixtures compile once, the heaviest files first (the order set in
# tests/conftest.py; `--no-loadscope-reorder` keeps xdist from reordering by test count).
# `make test` leaves out the checks marked slow (the benchmark harness end to end and its
# profilers, three of the four kill points of the fault injection and the killed results table,
# the batch compaction's equalities (off by default), a distributed kill-and-resume); `make
# test-all` runs every test. `make test` is sized to finish within 10 minutes on a 2-core host.
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder
test: setup
	$(PYTEST) -m "not slow" tests; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "make test: no tests were collected" >&2; fi; exit $$rc

test-all: setup
	$(PYTEST) tests; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "make test-all: no tests were collected" >&2; fi; exit $$rc

data: setup
	$(PY) -m egp_jax data synth --out $(DATA)

train: setup
	$(PY) -m egp_jax train --config $(CONFIG) --data $(DATA) --run $(RUN) $(if $(RESUME),--resume,)

eval: setup
	$(PY) -m egp_jax eval --run $(RUN) --split $(SPLIT)

bench: setup
	$(PY) -m experiments.bench.run --out runs/bench

clean-venv:
	rm -rf .venv
