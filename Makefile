# make setup: .venv with everything; make test: lint + tests; make demo: the pipeline, small.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO := runs/demo

# Python 3.12 (lerobot 0.6 needs >= 3.12; 3.12 is what is tested) or 3.13: from PATH, else from
# pyenv, 3.12 first.
PYTHON ?= $(shell for p in python3.12 python3.13 python3; do \
	  command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info[:2] not in ((3,12),(3,13)))' 2>/dev/null \
	  && { command -v $$p; exit 0; }; done; \
	if command -v pyenv >/dev/null 2>&1; then \
	  v=$$(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[23]\.[0-9]+$$' | sort -t. -k2,2n -k3,3n \
	    | awk -F. '$$2 == 12 { v12 = $$0 } { any = $$0 } END { print (v12 != "" ? v12 : any) }'); \
	  [ -n "$$v" ] && echo "$$(pyenv root)/versions/$$v/bin/python3"; fi)

.PHONY: setup test lint demo clean

setup: $(STAMP)

# bash for pipefail: a failing pip fails the set-up, though its output goes through grep
$(STAMP): SHELL := /bin/bash
$(STAMP): .SHELLFLAGS := -o pipefail -c
$(STAMP): pyproject.toml
	@if [ -z "$(PYTHON)" ]; then echo "error: Python 3.12 or 3.13 not found (install it, or pass PYTHON=...)" >&2; exit 2; fi
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq --disable-pip-version-check --upgrade pip
	@# pip's progress (what it collects, downloads, installs), not its warnings: setuptools'
	@# notes on the editable build are Python warnings (PYTHONWARNINGS), pip's own are lines
	@# "WARNING: ..." (e.g. an index of the local pip config that is not there) and its
	@# resolver's advice "INFO: ..." (when it tries several versions of one of Ray's
	@# dependencies: "This is taking longer than usual"); errors stay
	PYTHONWARNINGS=ignore::UserWarning $(PY) -m pip install --disable-pip-version-check \
	  -e ".[test,cluster]" 2>&1 | { grep --line-buffered -v -E '^(WARNING|INFO): ' || true; }
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check craft_data craft_model pipelines cli tests bench

# Whole test files on TEST_WORKERS processes (pytest-xdist), in the order conftest.py gives
# them (the slowest first, so that the workers finish together); TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
test: $(STAMP) lint
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# The whole pipeline at a small scale: collect, pretrain, finetune (belief frozen), evaluate,
# plot. Each step resumes (or is skipped) when its output is there already. One relabel per
# frame (2 variations per task), so pretraining takes the recipe: relabelled views and the goal.
demo: $(STAMP)
	$(VENV)/bin/craft collect $(DEMO)/ml10 --benchmark ML10 --variations 2 --meta-episodes 1 \
	  --episodes-per-meta 2 --max-steps 500 --relabel 1 --workers 2 --seed 0 --resume
	$(VENV)/bin/craft info $(DEMO)/ml10
	$(VENV)/bin/craft pretrain $(DEMO)/ml10 --out $(DEMO)/pretrain --belief craft --steps 60 \
	  --batch-size 4 --checkpoint-every 30 --seed 0 --resume
	$(VENV)/bin/craft probe $(DEMO)/pretrain $(DEMO)/ml10
	$(VENV)/bin/craft finetune --out $(DEMO)/finetune --belief craft --belief-init $(DEMO)/pretrain \
	  --belief-mode frozen --benchmark ML10 --frames 4000 --num-envs 2 --episodes-per-meta 2 \
	  --checkpoint-every 1 --seed 0 --resume
	rm -rf $(DEMO)/report
	$(VENV)/bin/craft evaluate $(DEMO)/finetune --benchmark ML10 --split all --variations 1 \
	  --episodes-per-meta 2 --out $(DEMO)/report --seed 0
	$(VENV)/bin/craft plot $(DEMO)/finetune --out $(DEMO)/figures --dataset $(DEMO)/ml10
	@echo "demo outputs in $(DEMO): ml10/ pretrain/ finetune/ report/report.md figures/"

clean:
	rm -rf $(DEMO)
