# The README's two commands: `make demo` and `make test`. Both set up .venv first.
VENV := .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)

.PHONY: setup lerobot-venv lerobot-venv-033 fixtures demo demo-quick test test-fast lint bench clean

setup:
	@bash scripts/setup.sh

# Optional LeRobot 0.4.4 side venv (.venv-lerobot): LeRobot interoperability tests and the ACT loss hook.
lerobot-venv:
	@bash scripts/lerobot-venv.sh

# Optional LeRobot 0.3.3 side venv (.venv-lerobot033): the last LeRobot that writes dataset format v2.1.
lerobot-venv-033:
	@bash scripts/lerobot-venv.sh --version 0.3.3

# Regenerate tests/fixtures/lerobot with the real LeRobot (both side venvs) and rewrite its MANIFEST.json.
fixtures:
	@bash scripts/make-fixtures.sh

demo: setup
	$(VENV)/bin/chi0 demo

demo-quick: setup
	$(VENV)/bin/chi0 demo --quick

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache build src/*.egg-info
