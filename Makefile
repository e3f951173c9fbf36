# calq: two commands on a fresh machine -- `make dataset` and `make test`.
# Every target depends on the install stamp, so nothing needs typing first. `make help` lists the
# targets and the variables below (make VAR=value TARGET).
#
#   SEQ=synthetic         the pipeline (`calq-datagen pipelines` lists them)
#   DATA_ROOT=DIR         substituted for ${DATA_ROOT} in the pipeline's paths
#   OUT=data/shards/SEQ   the dataset folder of `make dataset` and `make train`
#   WORKERS=2             generator processes
#   RUN=runs/SEQ          the run folder of `make train`
#   TRAIN_CONFIG=pipelines/train_small.yaml
#   RESUME=1              `make train`: continue the run in RUN from its last epoch
#   OVERWRITE=1           `make train`: replace the run in RUN (and its eval)
#   SLOW=1                `make test`: the slow tests too

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.calq-installed
SEQ ?= synthetic
DATA_ROOT ?=
OUT ?= data/shards/$(SEQ)
WORKERS ?= 2
RUN ?= runs/$(SEQ)
TRAIN_CONFIG ?= pipelines/train_small.yaml
RESUME ?= 0
OVERWRITE ?= 0
SLOW ?= 0

DATA_ROOT_OPT := $(if $(DATA_ROOT),--data-root $(DATA_ROOT),)
WORKERS_OPT := $(if $(WORKERS),--workers $(WORKERS),)
PYTEST_MARK := $(if $(filter 1,$(SLOW)),,-m "not slow")
FIT_OPT := $(if $(filter 1,$(RESUME)),--resume,)$(if $(filter 1,$(OVERWRITE)),--overwrite,)
# What the lint covers; mypy's files and strictness are in pyproject.toml ([tool.mypy]).
CHECKED := calq_common calq_datagen calq_train calq_check tests bench experiments

.PHONY: help install test lint typecheck dataset train bench clean
.DEFAULT_GOAL := install

help:
	@echo "make dataset   generate the shards of pipeline SEQ into OUT, then their stats"
	@echo "make train     fit on OUT into RUN (RESUME=1 continues it, OVERWRITE=1 replaces it), then eval"
	@echo "make test      lint, type check and the tests (SLOW=1: the slow ones too)"
	@echo "make lint | typecheck | bench | install | clean"
	@echo "variables: SEQ=$(SEQ) DATA_ROOT=$(DATA_ROOT) OUT=$(OUT) WORKERS=$(WORKERS) RUN=$(RUN)"
	@echo "           TRAIN_CONFIG=$(TRAIN_CONFIG) RESUME=$(RESUME) OVERWRITE=$(OVERWRITE) SLOW=$(SLOW)"

install: $(STAMP)

# Extras: dev (tests, lint, type check, pre-commit), dask, onnx, blosc (hdf5plugin), slam (ORB-SLAM3 wheel, Linux x86-64
# only; the marker in pyproject skips it elsewhere), ros (rosbags). constraints.txt pins every
# package of the tested environment (torch, the runtime libraries, the development tools, pip).
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -c constraints.txt pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev,dask,onnx,blosc,slam,ros]'
	touch $@

# CI runs this (.ci/run): the lint and the type check, then the tests.
test: lint typecheck
	$(BIN)/python -m pytest -q $(PYTEST_MARK) $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check $(CHECKED)
	$(BIN)/ruff format --check $(CHECKED)

typecheck: $(STAMP)
	$(BIN)/mypy

dataset: $(STAMP)
	$(BIN)/calq-datagen generate $(SEQ) $(DATA_ROOT_OPT) --out $(OUT) $(WORKERS_OPT)
	$(BIN)/calq-datagen stats --shards $(OUT) --plot $(OUT)/stats.png

train: $(STAMP)
	$(BIN)/calq-train fit --shards $(OUT) --config $(TRAIN_CONFIG) --out $(RUN) $(FIT_OPT)
	$(BIN)/calq-train eval --checkpoint $(RUN)/best.pt --shards $(OUT) --split test --out $(RUN)/eval

bench: $(STAMP)
	$(BIN)/python -m bench.run --out BENCHMARKS.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache *.egg-info build
