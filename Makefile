# Two commands do everything on a fresh machine:
#   make demo   set up .venv and run the main job (synthetic log -> ... -> report)
#   make test   set up .venv and run the test suite
# The venv is reused: the install step only reruns when pyproject.toml changes.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo-out

.PHONY: test demo lint bench clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch is pinned here (and only here) to the CPU build that this install step uses;
# pyproject keeps an open range so GPU users can bring their own build.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/vstrong demo --out $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for f in benchmarks/[a-z]*.py; do echo "== $$f"; OMP_WAIT_POLICY=PASSIVE $(BIN)/python $$f || exit 1; done

clean-venv:
	rm -rf $(VENV)
