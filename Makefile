# CollabVLA — the two commands the README starts with: `make quickstart` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.setup-done
# torch is installed first from its own pin; every later install takes it as a constraint so it is never replaced.
PIP     := $(BIN)/pip install --disable-pip-version-check -q -c constraints.txt

.PHONY: setup test test-slow quickstart benchmark table2 lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml requirements.lock constraints.txt scripts/setup_vulkan.sh scripts/setup_browser.sh
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --disable-pip-version-check -q "torch==2.13.0"
	$(PIP) -r requirements.lock
	$(PIP) "pytest==9.2.0" "ruff==0.17.7"
	$(PIP) --no-deps -e .
	bash scripts/setup_vulkan.sh
	bash scripts/setup_browser.sh
	@$(BIN)/python -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"
	@touch $(STAMP)

test: setup
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/python -m pytest

test-slow: setup
	$(BIN)/python -m pytest -m slow

quickstart: setup
	$(BIN)/collabvla quickstart

benchmark: setup
	$(BIN)/collabvla benchmark

table2: setup
	$(BIN)/collabvla table2

lint: setup
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/ruff format --check src tests benchmarks examples

bench: setup
	$(BIN)/python benchmarks/model.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
