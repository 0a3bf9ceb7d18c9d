# Two commands do everything on a fresh machine with Python 3.11 and make:
#   make demo   set up .venv, install barrax, train the quick safe value function on CartPole and report
#   make test   set up .venv, install barrax, lint and type-check, build the docs strictly and run the test suite (CI; the `slow` tests excluded)
# and `make test-slow` runs the `slow` tests: each trains a preset end to end and checks its stated quality.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow install lint docs bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,ray,tensorboard]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/barrax train svf --env cartpole-balance --preset quick --seed 0 --out runs/demo --overwrite

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/basedpyright
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet
	rm -f .pytest-report.xml
	@# a test whose worker crashed (an intermittent native fault in XLA) is rerun once, only if nothing else failed
	$(BIN)/python -m pytest -n 2 --dist loadgroup --durations=30 --junitxml=.pytest-report.xml -m "not slow" tests \
		|| $(BIN)/python tests/rerun_crashed.py .pytest-report.xml -p no:cacheprovider --durations=5

test-slow: $(STAMP)
	XLA_FLAGS="$$XLA_FLAGS --xla_backend_optimization_level=3" $(BIN)/python -m pytest -n 2 --dist loadgroup --durations=15 -m slow tests

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/basedpyright

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve

bench: $(STAMP)
	$(BIN)/python benchmarks/rollout_throughput.py

clean:
	rm -rf $(VENV) runs .site .pytest_cache .pytest-report.xml
