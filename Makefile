# The two commands of the README: `make demo` and `make test`. Both set up .venv from nothing.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray

.PHONY: demo test test-core test-slow lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The CPU build of PyTorch first: a plain `torch` requirement would pull a CUDA build of several GB.
	# 2.13.0+cpu is a local wheel here; PyPI has no +cpu builds, so elsewhere PyTorch's CPU index serves it.
	# GPU users: install the torch wheel for their CUDA first (see README), then run make.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q "torch==2.13.0+cpu" \
		|| $(BIN)/python -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Ray (the optional extra) only for the slow suite: tests/test_ray.py is marked slow as a whole.
$(RAY_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[dev,ray]'
	touch $(RAY_STAMP)

demo: $(STAMP)
	$(BIN)/python -m marl_sa.demo

# One pytest worker per core; a test file stays on one worker, so its module fixtures are built once.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# The tests that need no BlueSky (marked nobluesky by tests/conftest.py), with BlueSky made unimportable here and in
# every subprocess: one that reaches it fails instead of starting it.
test-core: $(STAMP)
	PYTHONPATH=$(CURDIR)/tests/without_bluesky $(BIN)/python -m pytest -q -m 'nobluesky and not slow'

test-slow: $(RAY_STAMP)
	$(BIN)/python -m pytest -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check marl_sa plugins tests experiments
	$(BIN)/mypy marl_sa/core marl_sa/rl

clean:
	rm -rf $(VENV) .bluesky .pytest_cache
