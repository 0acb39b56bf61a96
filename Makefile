# frx front doors. `make install test` is what CI runs (see .ci/run).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SCALE ?= paper
RUN_DIR ?= runs/wrench-$(SCALE)

.PHONY: install test smoke bench bench-scaling reproduce wheelhouse lint video

$(BIN)/frx:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"

install: $(BIN)/frx

# Two workers (pytest-xdist), whole files each, in the order tests/conftest.py sets: XLA compiles
# on about one core, so on a 2-core machine the smoke chain runs on one worker while the other
# files run on the other. TEST_WORKERS=0 runs everything in one process.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest tests -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=25

# The whole pipeline at smoke scale on the CPU (tiny counts, every code path); its last line is
# the report's path. Not through $(MAKE) reproduce: make would print "Leaving directory" after it.
smoke: install
	$(BIN)/frx reproduce scale=smoke run_dir=runs/smoke $(EXTRA)

bench: install
	$(BIN)/frx bench scale=$(SCALE)

# Multi-GPU weak scaling of env steps (with cameras) over 1, 2, 4, ... visible devices, then the
# wall time of train-residual and label-rollouts on each device count (needs a finished run dir).
PER_DEVICE ?= 4096
bench-scaling: install
	$(BIN)/frx bench scale=$(SCALE) "bench.batch_sizes=[$(PER_DEVICE)]" bench.render_only=true \
	  bench.scaling_per_device=$(PER_DEVICE)
	bash tools/scaling.sh $(RUN_DIR) $(SCALE)

video: install
	$(BIN)/frx video scale=$(SCALE) run_dir=$(RUN_DIR)

# From an empty run directory: demos, base policies, the constant-reward baseline for every
# phase, evaluate, backward foresight induction (Algorithm 1), evaluate (adds the foresight rows),
# the report -- all in one process (`frx reproduce`), so stages share compiled programs. Every stage
# skips itself when its outputs are up to date, so an interrupted `make reproduce` resumes.
# EXTRA adds overrides, e.g. EXTRA="ppo.num_envs=1024 ppo.rollout_len=32".
EXTRA ?=
reproduce: install
	$(BIN)/frx reproduce scale=$(SCALE) run_dir=$(RUN_DIR) $(EXTRA)

lint: install
	$(BIN)/ruff check frx tests

# Offline wheels for a GPU box with Python 3.12 and JAX but without MuJoCo/MJX/brax/hydra, then
# without MuJoCo's viewer/Filament parts and MJX's test models (38.6 -> 15.2 MB): a device call
# carries 64 MiB, wheelhouse and run-directory seed together (tools/slim_wheels.py).
wheelhouse:
	$(PY) -m pip download -q --only-binary=:all: --no-deps --python-version 3.12 \
	  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
	  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d wheelhouse \
	  mujoco==3.17.0 mujoco-mjx==3.17.0 brax hydra-core omegaconf==2.3.0 \
	  absl-py etils glfw pyopengl trimesh tqdm ml-collections jaxopt tensorboardX
	# omegaconf==2.3.0 pins antlr4 4.9.*, which PyPI has as an sdist only (pure Python).
	$(PY) -m pip download -q --no-deps --no-binary=:all: -d wheelhouse antlr4-python3-runtime==4.9.3
	$(PY) tools/slim_wheels.py wheelhouse
