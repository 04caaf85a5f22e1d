# Two commands: `make demo` (the main job) and `make test` (lint + test suite).
# Both create or refresh a git-ignored .venv from the project's own files first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo retiming-demo test lint venv clean

venv: $(STAMP)

# Reinstalled whenever the project's dependency files change.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,metaworld,aloha,libero,datasets,baselines,cluster]'
	touch $(STAMP)

# The main job: vanilla against AutoSpeed on a few Meta-World tasks (human-paced demos).
demo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python recipes/compare.py --config recipes/configs/metaworld_quick.yaml

# A demonstration of DCT retiming alone: one trajectory retimed at several speeds.
retiming-demo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python recipes/retiming_demo.py --out-dir out/retiming_demo

lint: $(STAMP)
	$(BIN)/ruff check autospeed_rl tests benchmarks recipes docs
	$(BIN)/ruff format --check autospeed_rl tests benchmarks recipes docs

# A worker per core (pytest-xdist); an idle worker takes tests queued for a busy one.
test: lint
	MPLBACKEND=Agg $(BIN)/python -m pytest -n auto --dist worksteal

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
