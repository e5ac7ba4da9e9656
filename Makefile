# Two-command setup: `make demo` and `make test` each create .venv from the pinned set when needed.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: venv test lint unit demo lock clean warm

venv: $(STAMP)

# Reinstalls only when the lock or the project metadata changed (a second `make test` installs nothing).
$(STAMP): requirements.lock pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check pip==26.3
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	@# Test only: the original MTCNN face weights ship inside facenet-pytorch; its own pins (old torch,
	@# torchvision) are not wanted, so it is installed without dependencies and kept out of the lock.
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps facenet-pytorch==2.6.0
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check station drivers simulators tests
	$(VENV)/bin/ruff format --check station drivers simulators tests
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

# A complete simulated inspection with the shipped models: starts the simulated cell, runs the demo recipe,
# prints the section table and verdict, writes demo-output/report/, stops the cell.
demo: $(STAMP) warm
	$(PY) -m simulators.demo

test: lint warm
	$(VENV)/bin/pytest -q -n 2 --dist loadgroup $(PYTEST_ARGS)

# Compile the renderer's numba kernels once into their on-disk cache, so that test workers and the
# simulated cell load them instead of compiling them in parallel (about 8 s of CPU when cold, 1 s warm).
warm: $(STAMP)
	$(PY) -c "import simulators.optics"

# Refresh the pinned set from the current venv (after changing dependencies in pyproject.toml).
lock: $(STAMP)
	@{ echo "# Pinned set that CI installs: runtime + dev + train extras. Regenerate with 'make lock'."; \
	  $(PY) -m pip freeze --exclude-editable | grep -v -E '^(glue-station|facenet-pytorch)' | sed 's/^torch==2.13.0+cpu/torch==2.13.0/'; \
	  $(PY) -m pip freeze --all | grep -E '^(setuptools|wheel)=='; } > requirements.lock

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache
