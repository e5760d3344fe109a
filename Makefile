# The two commands of the README: `make demo` and `make test`. Both set up .venv first.
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo demo-quick test test-fast lint bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/duet demo --out demo_out

demo-quick: setup
	.venv/bin/duet demo --quick --out demo_out

# lint: ruff's pyflakes, import-order and bugbear rules, and its formatter, as configured in pyproject.toml
lint: setup
	.venv/bin/ruff check src tests benchmarks scripts
	.venv/bin/ruff format --check src tests benchmarks scripts

test: lint
	.venv/bin/python -m pytest -q

test-fast: setup
	.venv/bin/python -m pytest -q -m "not slow"

bench: setup
	for b in benchmarks/*.py; do .venv/bin/python $$b || exit 1; done
