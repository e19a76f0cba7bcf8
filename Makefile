# The two commands of the README. Each does its own set-up on a fresh machine: a
# virtual environment in .venv with exactly the versions in uv.lock (uv itself
# comes pinned by hash from uv-bootstrap.txt).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# never fetch an interpreter: the machine's python3 is the one we use
export UV_PYTHON_DOWNLOADS := never
# --compile-bytecode below: the .pyc files are written at install, so that a
# machine with PYTHONDONTWRITEBYTECODE set does not compile numba's ~600
# modules from source in every process it starts (3.2 s of CPU a start)

.PHONY: demo test test-fast lint lock clean

$(STAMP): pyproject.toml uv.lock uv-bootstrap.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r uv-bootstrap.txt
	$(BIN)/uv sync -q --locked --all-extras --compile-bytecode
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/jointflow demo --force $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The whole suite on TEST_WORKERS processes (pytest-xdist): much of its time
# is spent waiting on subprocesses and real-time scenarios. Each module's tests
# stay on one worker (--dist loadgroup, the groups tests/conftest.py sets: a
# module's fixtures are made once, the router-outage scenarios one at a time). Two
# on two cores: more (3, 4) were faster on a loaded machine but broke the
# tests that bound a latency in real time; TEST_WORKERS=1 runs it serially.
TEST_WORKERS ?= 2
test: lint
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadgroup

# The fast tier (pure functions and in-memory buses, nothing marked slow, a
# few dozen property cases a target); tiers are unit, bus, procs and netns
# (tests/conftest.py): pytest -m TIER.
test-fast: $(STAMP)
	JOINTFLOW_HYPOTHESIS=fast $(BIN)/pytest -q -n 2 -m "(unit or bus) and not slow"

# Refresh the lock to the newest versions pyproject.toml allows, then prove them.
lock: $(STAMP)
	$(BIN)/uv lock --upgrade
	$(BIN)/uv sync -q --locked --all-extras --compile-bytecode
	$(MAKE) test

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache .pytest_cache
