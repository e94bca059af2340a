# tsc-twin: `make up` runs the whole service set, `make test` runs the tests.
# Both build .venv themselves on a fresh clone.
SHELL := /bin/bash
PY := .venv/bin/python
VENV_STAMP := .venv/.installed
export PYTHONPATH := $(CURDIR)
export MUJOCO_GL ?= egl

# Hardware is a variable away; empty means emulated.
SHELF_PORT ?=
CAN ?=
BUDGET ?=
NO_TWIN ?=
# The live Foxglove bridge in make up / make mirror: FOXGLOVE=1 (ws://localhost:8765) or FOXGLOVE=PORT.
FOXGLOVE ?=
# Several hosts: make up HOSTS=deploy/lab.json5 HOST=robot (services/launch/deploy.py).
HOSTS ?=
HOST ?=
# make test JUNIT=PREFIX: JUnit XML of each phase (PREFIX-parallel.xml, PREFIX-alone.xml).
JUNIT ?=
# Mutual TLS and the registry's access control on one host: TLS=1 (identities in CERTS_DIR) or TLS=DIR.
TLS ?=
CERTS_DIR ?= recordings/certs
TLS_DIR = $(if $(filter 1 yes on true,$(TLS)),$(CERTS_DIR),$(TLS))

.PHONY: venv ray up lab mirror test soak certs bench schemas replay view screenshots vulkan exp1 exp2 sweep compare sensitivity multitask firmware firmware-qemu clean

venv: $(VENV_STAMP)
$(VENV_STAMP): pyproject.toml
	python3.11 -m venv .venv || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	# torch first, exactly 2.13.0: the CPU wheel (any other spec pulls a CUDA build).
	$(PY) -m pip install -q torch==2.13.0
	# foxglove: the optional live bridge (make up FOXGLOVE=1), which make test also tests.
	$(PY) -m pip install -q -e '.[dev,foxglove]'
	touch $(VENV_STAMP)

# The optional extra [ray] (experiments on a Ray cluster): installed where a target needs it, e.g. ARGS="--ray auto".
RAY_STAMP := .venv/.ray-installed
ray: $(RAY_STAMP)
$(RAY_STAMP): $(VENV_STAMP)
	$(PY) -m pip install -q -e '.[ray]'
	touch $(RAY_STAMP)
# exp1/exp2/sweep/compare need it only when ARGS asks for a cluster
RAY_IF_ASKED = $(if $(findstring --ray,$(ARGS)),ray)

schemas: venv
	$(PY) -m schemas.build

up: venv
	SHELF_PORT="$(SHELF_PORT)" CAN="$(CAN)" BUDGET="$(BUDGET)" NO_TWIN="$(NO_TWIN)" HOSTS="$(HOSTS)" HOST="$(HOST)" \
	  TLS_DIR="$(TLS_DIR)" FOXGLOVE="$(FOXGLOVE)" $(PY) -m services.launch up

# A lab session: make up's first take and skill, then it stays up (tsc teach / tsc perform) until Ctrl-C.
lab: venv
	SHELF_PORT="$(SHELF_PORT)" CAN="$(CAN)" BUDGET="$(BUDGET)" NO_TWIN="$(NO_TWIN)" HOSTS="$(HOSTS)" HOST="$(HOST)" PLAN_FROM="$(PLAN_FROM)" \
	  TLS_DIR="$(TLS_DIR)" FOXGLOVE="$(FOXGLOVE)" $(PY) -m services.launch lab

mirror: venv
	SHELF_PORT="$(SHELF_PORT)" CAN="$(CAN)" HOSTS="$(HOSTS)" HOST="$(HOST)" TLS_DIR="$(TLS_DIR)" \
	  FOXGLOVE="$(FOXGLOVE)" $(PY) -m services.launch mirror

# Two phases, each run whatever the other did: the `parallel` modules two at a time (one per core),
# then the rest alone (tests/conftest.py: PARALLEL_MODULES says which and why). JUNIT=PREFIX writes
# PREFIX-parallel.xml and PREFIX-alone.xml for a CI to collect.
test: venv vulkan
	@rc=0; \
	$(PY) -m pytest -q --durations=5 -n 2 --dist loadfile -m "parallel and not soak" \
	  $(if $(JUNIT),--junitxml=$(JUNIT)-parallel.xml) tests || rc=$$?; \
	$(PY) -m pytest -q --durations=10 -m "not parallel and not soak" \
	  $(if $(JUNIT),--junitxml=$(JUNIT)-alone.xml) tests || rc=$$?; \
	exit $$rc

# The long soaks (pytest marker `soak`, which make test leaves out): e.g. 1,000 shelf unplugs, a Ray
# cluster losing a node mid-experiment (tests/test_cluster.py, hence the [ray] extra).
soak: venv ray
	$(PY) -m pytest -q --durations=10 -m soak tests

# A CA and a key + certificate per service identity for mutual TLS (keys 0600): make certs CERTS_DIR=...
certs: venv
	$(PY) -m services.security certs $(CERTS_DIR)

bench: venv ray   # ray: bench/bench_cluster.py times the sweep on Ray nodes
	$(PY) -m bench

replay: venv
	$(PY) -m services.replay $(FILE) $(ARGS)

view: venv
	$(PY) -m services.viewer --mcap $(FILE) --save $(basename $(FILE)).rrd $(ARGS)

# Pictures of every tab of a run (the native viewer headless on software Vulkan): make screenshots FILE=run.mcap
OUT ?= docs/img
screenshots: venv vulkan
	@test -n "$(FILE)" || { echo "usage: make screenshots FILE=recordings/<run>.mcap|.rrd [OUT=docs/img]"; exit 2; }
	$(PY) -m services.viewer.screenshots "$(FILE)" --out "$(OUT)"

# Mesa's software Vulkan for the headless viewer, where apt can install it (else the screenshot test skips).
vulkan:
	@ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1 || DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
	  mesa-vulkan-drivers >/dev/null 2>&1 || echo "make: no Vulkan driver (apt-get install mesa-vulkan-drivers): screenshots skip"

# The shelf's STM32 firmware (firmware/shelf/, docs/shelf-firmware.md): make firmware builds the NUCLEO-F446ZE's
# firmware/shelf/build/nucleo-f446ze/shelf.{elf,bin}, installing the Arm toolchain first where it is missing;
# FIRMWARE_CHANNELS=3 for the planar shelf. make firmware-qemu runs the firmware itself in QEMU's netduino2.
FIRMWARE_CHANNELS ?= 20
# apt-get where the tool is missing (sudo unless root), the package lists refreshed once if they are stale.
APT_NEED = need() { command -v $$1 >/dev/null && return; shift; s=$$([ "$$(id -u)" = 0 ] || echo sudo); \
  $$s env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$$@" || \
  { $$s apt-get update -q && $$s env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$$@"; }; }
firmware:
	@$(APT_NEED); need arm-none-eabi-gcc gcc-arm-none-eabi binutils-arm-none-eabi
	$(MAKE) -C firmware/shelf nucleo CHANNELS=$(FIRMWARE_CHANNELS)

firmware-qemu: venv
	@$(APT_NEED); need arm-none-eabi-gcc gcc-arm-none-eabi binutils-arm-none-eabi && need qemu-system-arm qemu-system-arm
	$(MAKE) -C firmware/shelf qemu
	$(PY) -m pytest -q -rs tests/test_firmware.py -k qemu

exp1: venv $(RAY_IF_ASKED)
	$(PY) -m experiments exp1 $(ARGS)

exp2: venv $(RAY_IF_ASKED)
	$(PY) -m experiments exp2 $(ARGS)

sweep: venv $(RAY_IF_ASKED)
	$(PY) -m experiments sweep $(ARGS)

# TSC against the alternatives (methods x demonstrations x 10 seeds): make compare ARGS=--quick
compare: venv $(RAY_IF_ASKED)
	$(PY) -m experiments.compare $(ARGS)

# Sensitivity on success: Table 5's groups with and without TSC, and TSC's lambda x eta x eps grid
sensitivity: venv $(RAY_IF_ASKED)
	$(PY) -m experiments.sensitivity $(ARGS)

# Many tasks taught from takes (six turns through the shelf path, four arms each, skills composed):
# make multitask (15-30 min on 2 cores), ARGS="--smoke --out /tmp/mt" in about a minute
multitask: venv
	$(PY) -m experiments.multitask $(ARGS)

clean:
	rm -rf .venv .pytest_cache
