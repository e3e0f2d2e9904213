# ponymitsuba: `make demo` and `make test` each install everything first.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test test-slow bench clean

setup:
	./scripts/setup.sh

demo: setup
	$(VENV)/bin/ponymitsuba demo --out out

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

clean:
	rm -rf out build *.egg-info .pytest_cache
