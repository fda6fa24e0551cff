# Two commands do all set-up on a machine with only Python: `make train` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
ARGS ?=
# Python compiles what it imports on first use and keeps the bytecode (--no-compile below relies on it), also
# where the environment says not to write it: without the cache every process, each sweep job and test worker
# among them, would compile torch and Lightning again (12 s an import instead of 5 here).
unexport PYTHONDONTWRITEBYTECODE

.PHONY: install train test test-fast lint bench results clean reproduce

# torch==2.13.0 first: a looser pin would make pip pull a multi-GB CUDA build on CPU machines. setuptools in
# the venv itself, so the editable install needs no isolated build environment (a download and install less).
# The stamp is newer than pyproject.toml once installed, so a second run installs nothing. --no-compile: only
# what is imported gets compiled (see above), instead of pip compiling every file of torch up front (a third of
# a fresh install's time).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --no-compile --disable-pip-version-check "torch==2.13.0" "setuptools>=64"
	$(PY) -m pip install -q --no-compile --disable-pip-version-check --no-build-isolation -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

train: $(STAMP)
	$(PY) train.py $(ARGS)

# two workers on two cores (tests/conftest.py gives each one thread and keeps tests that share a trained
# fixture together); ARGS="-n 0" runs them in one process
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup $(ARGS)

# the edit loop: everything but the subprocess sweeps and end-to-end trainings (under a minute), two workers
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m "not slow" $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check surgformer tests train.py

bench: $(STAMP)
	$(PY) -m surgformer.bench $(ARGS)

# the tables of README.md and docs/ from the committed records in results/ (docs/results.md says how to add one)
results: $(STAMP)
	$(PY) -m surgformer.report --tables results

clean:
	rm -rf $(VENV) outputs .pytest_cache

# The paper's five LOUO rows on a JIGSAWS copy, then its three tables: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing
DATA ?= ../shared/data/jigsaws
TASK ?= Suturing
OUT ?= multirun/reproduce-$(TASK)
reproduce: $(STAMP)
	for row in recog_mtm recog_psm pred_mtm pred_psm traj_psm; do \
	  $(PY) train.py -m +experiment=paper_$$row data=jigsaws data.root=$(DATA) data.task=$(TASK) \
	    trainer.enable_progress_bar=false hydra.sweep.dir=$(OUT)/paper_$$row $(ARGS) || exit 1; \
	done
	$(PY) -m surgformer.report --paper $(OUT)
