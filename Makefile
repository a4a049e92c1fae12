# nightsteps: two commands do all set-up on a fresh machine with Python 3.11:
#   make repro   create .venv, install the project, run the DVC pipeline (default profile)
#   make test    create .venv if needed, run the test suite (smoke profile, tiny fixtures)
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Pytest options, e.g. `make test PYTEST_ARGS="-k metrics"`.
PYTEST_ARGS ?=
# Test processes (pytest-xdist; each test uses one thread, tests/conftest.py). Whole files go to
# one worker (--dist loadfile) so module-scoped fixtures such as the smoke DAG are built once, in
# the order of tests/conftest.py (slowest files first: --no-loadscope-reorder).
# `make test PYTEST_WORKERS=0` runs in this process.
PYTEST_WORKERS ?= 2

.PHONY: repro ablations test bench venv nuscenes notebooks profile sweep clean-venv dvc-yaml check

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), f"Python 3.11 is required, found {sys.version}"'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[nuscenes]'
	# The nuScenes devkit pins numpy<2 and opencv-python-headless, which would replace our
	# opencv-contrib-python-headless and numpy 2; its runtime needs are the `nuscenes` extra
	# above, so the devkit itself goes in without its pins (see docs/datasets.md).
	$(PY) -m pip install --quiet --no-compile --no-deps nuscenes-devkit==1.2.0
	# Byte-compile what pip installed on every core (pip compiles on one: 45 of its 80 s on a
	# 2-core host, 26 s this way). Like pip, files written for a newer Python (torch's py312
	# test samples) stay uncompiled, so compile_dir's status is not an error.
	$(PY) -c 'import compileall, sysconfig; compileall.compile_dir(sysconfig.get_paths()["purelib"], quiet=2, workers=0)'
	touch $(STAMP)

venv: $(STAMP)

nuscenes: $(STAMP)

# PASSIVE: OpenMP threads sleep instead of spinning while they wait, about 2x faster on a
# 2-core machine that also runs anything else, 1.15-1.5x slower on an idle one (README,
# Benchmarks). `OMP_WAIT_POLICY=default make repro` leaves the library default.
# REPRO_JOBS stages run at once, each with REPRO_THREADS OpenMP threads (stages/tooling/repro.py:
# two one-thread training runs side by side do 2.3x the work of one two-thread run on 2 cores).
# `make repro REPRO_JOBS=1 REPRO_THREADS=2` runs the stages one after the other, as `dvc repro report`.
REPRO_JOBS ?= 2
REPRO_THREADS ?= 1
REPRO := $(PY) -m stages.tooling.repro --jobs $(REPRO_JOBS) --threads $(REPRO_THREADS)
repro: $(STAMP)
	policy="$${OMP_WAIT_POLICY:-PASSIVE}"; \
	if [ "$$policy" = default ]; then unset OMP_WAIT_POLICY; else export OMP_WAIT_POLICY="$$policy"; fi; \
	$(REPRO) report

# Table II by one command: the ablation variants of the paper (separate SIE, joint SIE, + M_h,
# + M_uc, + M_uc + denoise) beside MD2 and RNW, each with every seed of `seeds`, as one DVC
# experiment in the workspace (run as `make repro` runs, then recorded by `dvc exp save`); artifacts/report/results.md then holds the ablation table with
# paired intervals (`dvc exp show --md` compares it with other experiments).
# ABLATION_SEEDS (e.g. '[1024,1]') replaces `seeds` for this experiment; empty keeps params.yaml's.
ABLATION_METHODS ?= [md2,md2_aa,he,rnw,oracle_md2,steps_separate,steps_nomask,steps_mh,steps]
ABLATION_DENOISED ?= [steps_denoise]
ABLATION_SEEDS ?=
ablations: $(STAMP)
	policy="$${OMP_WAIT_POLICY:-PASSIVE}"; \
	if [ "$$policy" = default ]; then unset OMP_WAIT_POLICY; else export OMP_WAIT_POLICY="$$policy"; fi; \
	$(REPRO) report -S 'night_methods=$(ABLATION_METHODS)' -S 'denoised_night_methods=$(ABLATION_DENOISED)' \
	  $(if $(ABLATION_SEEDS),-S 'seeds=$(ABLATION_SEEDS)') --save-experiment

test: $(STAMP)
	$(PY) -m pytest $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder) $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) bench/run_all.py

# Rewrite params.yaml from a profile (smoke | default | paper_nuscenes | paper_robotcar | paper_carla_epe).
profile: $(STAMP)
	$(PY) -m stages.tooling.profiles $(NAME)

# Regenerate the stage notebooks from stages/tooling/notebooks.py (they are committed without outputs).
notebooks: $(STAMP)
	$(PY) -m stages.tooling.notebooks

# A sweep of DVC experiments, e.g.
#   make sweep SET='train_night.steps.mask=mh,none'
# runs one experiment per value (comma-separated values make a grid; SET may hold several
# -S arguments: SET="a=1,2 -S b=3"), one after the other, each `dvc exp run --temp` in its own
# copy of the repository (stages/tooling/sweep.py: DVC's celery queue proved unreliable here),
# and prints the comparison table.
sweep: $(STAMP)
	@test -n "$(SET)" || { echo "usage: make sweep SET='section.key=value1,value2'" >&2; exit 2; }
	$(PY) -m stages.tooling.sweep -S $(SET)

clean-venv:
	rm -rf $(VENV)

# Rewrite dvc.yaml and prepare/dvc.yaml from the stage table (stages/tooling/stage_table.py).
dvc-yaml: $(STAMP)
	$(PY) -m stages.tooling.dvc_yaml

# The generated files are what their sources write: the pipeline files (the stage table), the
# stage notebooks (stages/tooling/notebooks.py), and no import goes up a layer.
check: $(STAMP)
	$(PY) -m stages.tooling.dvc_yaml --check
	$(PY) -m stages.tooling.notebooks --check
	$(PY) -m stages.tooling.architecture > /dev/null
