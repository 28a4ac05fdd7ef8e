# Two commands: `make run` trains the default agent, `make test` runs the test suite.
# Both create .venv if missing and install the package with its test, distributed (Ray), tune (Optuna) and logger
# (wandb, mlflow) extras, torch
# pinned by constraints.txt.
VENV ?= .venv
PY := $(VENV)/bin/python
ARGS ?=
PYTEST_ARGS ?=
# A variable given on make's command line that is none of these is a run.py override meant for ARGS:
# refuse it rather than silently train the default (`make run total_frames=1000`).
TAKEN := ARGS PYTEST_ARGS VENV
STRAY := $(filter-out $(TAKEN),$(foreach v,$(.VARIABLES),$(if $(filter command line,$(origin $(v))),$(v))))
ifneq ($(STRAY),)
$(error make takes run.py overrides in ARGS, not as make variables ($(STRAY)): make run ARGS="$(foreach v,$(STRAY),$(v)=$($(v)))")
endif

.PHONY: run demo test test-fast bench clean

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q -e ".[test,distributed,tune,wandb,mlflow]" -c constraints.txt
	touch $@

run: $(VENV)/.installed
	$(PY) run.py $(ARGS)

# A run that shows learning in about two minutes: the lean recipe on Pendulum-v1, from -1,400 to about -150.
demo: $(VENV)/.installed
	$(PY) run.py env=pendulum recipe=lean total_frames=16000 data.warmup_frames=2000 eval.interval_frames=1000 \
		eval.final_episodes=20 $(ARGS)

test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS)

# The quick tier while developing: the unit tests, without the files that train agents (tests/conftest.py).
test-fast: $(VENV)/.installed
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_update.py $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
