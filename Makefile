VENV ?= .venv
# RLlib's own environment: ray[rllib] pins gymnasium==1.2.2 (pyproject.toml, the rllib extra)
RLLIB_VENV ?= .venv-rllib
PYTHON ?= python3
# The CPU build of torch, installed before stable-baselines3 so pip never resolves
# a multi-GB CUDA build; override elsewhere, e.g. `make test TORCH=torch`.
TORCH ?= torch==2.13.0
PY := $(VENV)/bin/python
RLLIB_PY := $(RLLIB_VENV)/bin/python
# What runs in RLlib's environment: the RLlib tests, and the env, multi-agent env and import tests on the
# gymnasium RLlib pins (what RLlib drives); the rest of the suite runs once, in the main environment
RLLIB_TESTS ?= tests/test_rllib.py tests/test_env.py tests/test_multi_agent.py tests/test_imports.py

.PHONY: run simulate test test-rllib bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[train,test,pettingzoo,mpc,ray]"
	touch $@

$(RLLIB_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(RLLIB_VENV)
	$(RLLIB_PY) -m pip install --quiet --upgrade pip
	$(RLLIB_PY) -m pip install --quiet "$(TORCH)"
	$(RLLIB_PY) -m pip install --quiet -e ".[rllib,train,test,pettingzoo,mpc]"
	touch $@

# The main job on built-in defaults: the full evaluation report (baselines and
# the shipped policy) in reports/default/.
# --overwrite: a second run replaces the first one's report (evaluate refuses a non-empty folder otherwise)
run: $(VENV)/.installed
	$(PY) -m platoon_gym.train.evaluate --overwrite

simulate: $(VENV)/.installed
	$(PY) -m platoon_gym.train.simulate

bench: $(VENV)/.installed
	$(PY) -m benchmarks.bench

test: $(VENV)/.installed
	$(PY) -m pytest -q

# The RLlib tests with RLlib installed, and the envs' tests on the gymnasium it pins (1.2.2)
test-rllib: $(RLLIB_VENV)/.installed
	$(RLLIB_PY) -m pytest -q $(RLLIB_TESTS)

clean:
	rm -rf $(VENV) $(RLLIB_VENV) simulate-output reports
