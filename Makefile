# Two commands do all set-up on a fresh clone: `make demo` and `make test`.
# Both create or refresh .venv from the pinned requirements-dev.txt first (the runtime list
# requirements.txt, which Blender's Install dependencies also follows, plus the test tools).
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_ARGS ?=
# Spinning idle OpenMP threads starve the working ones on small machines.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: test demo bench venv zip

$(VENV)/.stamp: requirements.txt requirements-dev.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "needs $(PYTHON) (Python 3.11, as Blender 4.2-5.0 bundle)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements-dev.txt
	touch $@

venv: $(VENV)/.stamp

test: $(VENV)/.stamp
	$(PY) -m pytest tests

demo: $(VENV)/.stamp
	$(PY) scripts/demo.py $(DEMO_ARGS)

bench: $(VENV)/.stamp
	for b in bench/*.py; do OMP_NUM_THREADS=2 $(PY) $$b || exit 1; done

zip: $(VENV)/.stamp
	$(PY) scripts/build_extension.py
