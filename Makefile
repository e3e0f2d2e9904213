# ponymitsuba: `make demo` and `make test` each install everything first.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo lint test test-slow bench clean

setup:
	./scripts/setup.sh

demo: setup
	$(VENV)/bin/ponymitsuba demo --out out

# Lint and import order (ruff, configured in pyproject.toml); CI runs this before `make test`.
lint: setup
	$(VENV)/bin/ruff check .

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

# Renderer and training-step benchmarks (each prints a table; minutes on a CPU).
bench: setup
	$(VENV)/bin/ponymitsuba bench render
	$(VENV)/bin/ponymitsuba bench train

clean:
	rm -rf out build *.egg-info .pytest_cache
