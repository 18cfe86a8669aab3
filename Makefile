# calligrax: `make train` and `make test` are all a fresh clone needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: setup train demos eval ablations test test-all demo lint clean

setup: $(STAMP)

# (Re)install when the venv is missing or pyproject.toml changed.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Generates the default demonstrations when they are missing, then trains the default model.
train: $(STAMP)
	$(BIN)/python -m calligrax.train

demos: $(STAMP)
	$(BIN)/python -m calligrax.demos

# Closed-loop evaluation of the latest run under runs/.
eval: $(STAMP)
	$(BIN)/python -m calligrax.eval --seeds 64

# The paper's ablation study: the model and its five ablations, training seeds 0 1 2 each, on
# plain cloning and on the default (DAgger) recipe, eval --seeds 64 per run; resumes what is
# done; writes experiments/ablations/RESULTS.md and its figures. 36 jobs; on the 2-core CPU a
# plain job took 12 to 34 min and a default one 27 to 34; twelve plain jobs took 13 min on one
# H200 with ABLATION_ARGS="--jobs 6".
ablations: $(STAMP)
	$(BIN)/python experiments/ablations/run.py $(ABLATION_ARGS)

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
