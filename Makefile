# calligrax: `make train` and `make test` are all a fresh clone needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: setup train test test-all demo lint clean

setup: $(STAMP)

# (Re)install when the venv is missing or pyproject.toml changed.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

train: $(STAMP)
	$(BIN)/python -m calligrax.train

demo: $(STAMP)
	$(BIN)/python -m calligrax.expert 永 --out written.png

test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check calligrax tests experiments
	$(BIN)/ruff format --check calligrax tests experiments

clean:
	rm -rf $(VENV) .pytest_cache
