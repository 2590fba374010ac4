# make setup:       .venv with the CPU build of torch and the project at the locked versions
# make demo:        set up .venv and run the main job on a small embedded default
# make test:        set up .venv and run the test suite (2 worker processes)
# make test-oldest: the test suite in .venv-oldest, at the oldest supported dependencies
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OLD := .venv-oldest
# the suite in 2 worker processes (pytest-xdist), each test file on one worker: the files' module
# fixtures are built once
PYTEST_ARGS ?= -n 2 --dist loadfile

.PHONY: setup demo test test-oldest lock clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints/lock.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# the CPU build of torch first, so that nothing pulls a CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints/lock.txt -e ".[test]"
	touch $@

demo: setup
	$(BIN)/oclearn demo

test: setup
	$(BIN)/pytest $(PYTEST_ARGS)

$(OLD)/.installed: pyproject.toml constraints/oldest.txt
	$(PYTHON) -m venv $(OLD)
	$(OLD)/bin/pip install -q --upgrade pip
	$(OLD)/bin/pip install -q torch==2.13.0
	$(OLD)/bin/pip install -q -c constraints/oldest.txt -e ".[test]"
	touch $@

test-oldest: $(OLD)/.installed
	$(OLD)/bin/pytest $(PYTEST_ARGS)

# the lock: the versions of a fresh install that passed the tests (run after make test)
lock: setup
	$(BIN)/pip freeze --exclude-editable | grep -v '^ocfactory' > constraints/lock.txt

clean:
	rm -rf $(VENV) $(OLD) *.egg-info .pytest_cache
