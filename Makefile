# Two commands do all set-up on a fresh machine with python3:
#   make run   - create .venv, install from the lock, run the main job on the embedded default
#   make test  - same set-up, then lint, type check and the whole test suite
# The lock (requirements.lock: every dependency, transitive, pinned with hashes, for CPython 3.11 on
# linux x86_64) is what these commands install; pyproject.toml keeps the ranges a library user needs.
#   make lock         - re-resolve the lock from pyproject.toml against today's index (on purpose)
#   make test-latest  - lint, types and tests in .venv-latest against the newest releases (no lock)
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
LOCK    := requirements.lock
EXTRAS  := dev bench env tools
comma   := ,
empty   :=
space   := $(empty) $(empty)
RUN_ARGS ?= --trials 3 --out runs/default
LATEST  := .venv-latest
CHECK_PATHS := protocols sim_host robots services

.PHONY: run test lint typecheck unit bench clean lock test-latest

# The stamp is remade only when the lock, pyproject or this Makefile changes, so a second `make test` installs nothing.
# uv comes first, by pip, with its own hashes from the lock; then uv installs the whole lock (--no-deps:
# the lock is the whole tree, every file checked against its hash) and the project itself, editable, with
# the locked setuptools (no build isolation, so nothing unpinned is fetched to build it).
$(STAMP): $(LOCK) pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	awk '/^uv==/{p=1;print;next} p&&/^ +--hash/{print;next} p&&/^[^ ]/{exit}' $(LOCK) > $(VENV)/uv.lock.txt
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --require-hashes -r $(VENV)/uv.lock.txt
	$(BIN)/uv pip install --quiet --python $(BIN)/python --no-deps --require-hashes -r $(LOCK)
	$(BIN)/uv pip install --quiet --python $(BIN)/python --no-deps --no-build-isolation -e .
	$(BIN)/python -m services.envs.autoregister > /dev/null  # gymnasium.make("apprentice/...") with nothing imported first
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/apprentice run $(RUN_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check $(CHECK_PATHS) tests

typecheck: $(STAMP)
	$(BIN)/mypy $(CHECK_PATHS)

# Two workers, a test file each at a time (--dist loadfile: a file's fixtures and processes stay on one
# worker): the integration tests wait on their processes as much as they compute, so two files at once
# take about half the wall time of one after the other (14 min -> 7 min on this 2-core machine).
unit: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

test: lint typecheck unit

# A named quick set (each bench's own defaults; `apprentice bench --help` lists all of them, some take
# many minutes): make bench BENCH="sim bayes" runs others.
BENCH ?= wire irl
bench: $(STAMP)
	@for b in $(BENCH); do echo "== apprentice bench $$b --json"; $(BIN)/apprentice bench $$b --json || exit $$?; done

lock: $(STAMP)
	$(BIN)/uv pip compile pyproject.toml $(addprefix --extra ,$(EXTRAS)) \
	  --generate-hashes --python-version 3.11 --python-platform x86_64-unknown-linux-gnu \
	  --no-header --quiet --upgrade -o $(LOCK)
	@echo "$(LOCK) re-resolved; run make test, then commit it"

# Against the newest releases, in a venv of its own, so that drift is seen on purpose.
test-latest:
	rm -rf $(LATEST)
	$(PY) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(LATEST)/bin/python -m pip install --quiet --disable-pip-version-check --upgrade -e '.[$(subst $(space),$(comma),$(EXTRAS))]'
	$(LATEST)/bin/python -m services.envs.autoregister > /dev/null
	@echo "newest releases used:"; $(LATEST)/bin/python -m pip freeze --exclude-editable | sed 's/^/  /'
	$(LATEST)/bin/ruff check $(CHECK_PATHS) tests
	$(LATEST)/bin/mypy $(CHECK_PATHS)
	$(LATEST)/bin/python -m pytest -q -n 2 --dist loadfile

clean:
	rm -rf $(VENV) $(LATEST) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
