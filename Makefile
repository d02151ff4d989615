# Entry points that set everything up on a fresh machine:
#   make demo   — create the environment if missing, then run a small DIPA job end to end
#   make test   — create the environment if missing, then run the test suite
#   make lint   — create the environment if missing, then check lint and import order (ruff)
# The environment is .venv, made with Python ≥ 3.12 (.python-version selects pyenv's 3.12).

VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export HF_HUB_OFFLINE := 1
export MUJOCO_GL := egl

.PHONY: demo test lint bench env

env: $(STAMP)

$(STAMP): pyproject.toml $(wildcard plugins/*/pyproject.toml)
	@python3 -c 'import sys; sys.exit(sys.version_info < (3, 12))' || \
	  { echo "dipa needs Python >= 3.12 (python3 is $$(python3 --version)); with pyenv: pyenv install 3.12" >&2; exit 1; }
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -m pip install --quiet $(addprefix -e ,$(wildcard plugins/*))  # LeRobot's plugins (docs/lerobot.md)
	@touch $@

demo: $(STAMP)
	$(VENV)/bin/dipa demo

test: $(STAMP)
	$(PY) -m pytest -q -n 2

lint: $(STAMP)
	$(VENV)/bin/ruff check dipa_cli tests benchmarks plugins

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done
