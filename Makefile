# Two commands: `make run` and `make test`. Both create .venv when missing and install into it.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_JOBS ?= 2

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/soma-bt run --tree hybrid --formation seven-a --seed 0

# The suite in two parts: the tests that compute run on TEST_JOBS workers (pytest-xdist); then the
# ones that talk to the fake UR controller in real time (marker `realtime`) run alone, one at a
# time, as their latency checks and the standard UR ports need. Both parts always run.
test: $(STAMP)
	@$(BIN)/python -m pytest -q -n $(TEST_JOBS) -m "not realtime"; computed=$$?; \
	$(BIN)/python -m pytest -q -m realtime; realtime=$$?; \
	test $$computed -eq 0 && test $$realtime -eq 0

lint: $(STAMP)
	$(BIN)/ruff check soma_bt tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) build *.egg-info
