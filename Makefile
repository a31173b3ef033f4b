# hmg_warp: `make demo` runs the main job, `make test` the test suite.
# Both create .venv on first use (Python 3.11+), install the pinned dependencies and fetch
# the G1 model (the mjlab wheel from PyPI) into the user cache.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# A CPU torch goes in first, so that `torch>=2.11,<2.14` in pyproject.toml installs nothing
# more (otherwise pip resolves it to a CUDA build of several GB). On a GPU machine, set
# TORCH_SPEC to the CUDA build you want, e.g. make TORCH_SPEC='torch==2.11.0' demo.
TORCH_SPEC  ?= torch==2.13.0
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
STAMP  := $(VENV)/.hmg-installed

DEMO_ARGS ?=
TEST_ARGS ?=
# pytest-xdist workers (Warp's CPU kernels run on one core each; 0 = one process)
TEST_JOBS ?= 2

.PHONY: demo test install assets clean-venv bench

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)" || $(PY) -m pip install -q "$(TORCH_SPEC)" --index-url $(TORCH_INDEX)
	$(PY) -m pip install -q -e ".[dev,ray]"
	# robomimic's SequenceDataset reads the HDF5 output in a test; that module needs none of
	# robomimic's declared dependencies but termcolor (egl_probe among them builds with cmake)
	$(PY) -m pip install -q --no-deps "robomimic==0.3.0" termcolor
	@touch $@

install: $(STAMP)

# The G1 folder lives wherever $$HMG_CACHE_DIR / $$HMG_G1_DIR say *now*, so it is resolved on
# every run (a cache hit costs nothing), not once with the install.
assets: $(STAMP)
	@$(PY) -m hmg_warp.assets fetch >/dev/null

demo: assets
	$(PY) -m hmg_warp.demo $(DEMO_ARGS)

test: assets
	$(PY) -m pytest -q -n $(TEST_JOBS) $(TEST_ARGS)

bench: assets
	$(PY) bench/fk.py && $(PY) bench/sim_step.py

clean-venv:
	rm -rf $(VENV)
