# dwmp: `make demo` and `make test` set everything up from a bare machine with Python 3.12.
SHELL := /bin/bash

# A Python >= 3.12: a working python3.12/python3.13 on PATH first, else one that pyenv has.
PYTHON ?= $(shell for p in python3.12 python3.13 python3; do \
	  if command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then command -v $$p; exit 0; fi; done; \
	  root=$$(pyenv root 2>/dev/null || echo $$HOME/.pyenv); \
	  for v in $$(ls -d $$root/versions/3.1[2-9]* 2>/dev/null | sort -V); do \
	    if $$v/bin/python3 -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then echo $$v/bin/python3; exit 0; fi; done)

VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.dwmp-installed
# Everything stays offline from the Hugging Face Hub and keeps caches inside the repository.
export HF_HUB_OFFLINE := 1
export HF_HOME ?= $(CURDIR)/.cache/huggingface
export HF_LEROBOT_HOME ?= $(CURDIR)/datasets
export MPLBACKEND := Agg

.PHONY: install assets demo lint test bench clean

$(STAMP): pyproject.toml constraints.txt
	@if [ -z "$(PYTHON)" ]; then echo "error: Python >= 3.12 not found (install it, or run: make PYTHON=/path/to/python3.12)"; exit 1; fi
	@echo "using $(PYTHON) ($$($(PYTHON) --version))"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

assets: install
	$(BIN)/dwmp assets

DEMO_DATASET := datasets/local/demo_teacher
DEMO_RUN := runs/demo_wm
DEMO_STUDENT := runs/demo_student

demo: assets
	$(BIN)/dwmp eval --policy teacher --scenes ceil,bar,narrow,mbar,mceilbar --split seen --episodes 3 --seed 0 --json out/demo/eval_seen.json
	$(BIN)/dwmp eval --policy teacher --scenes ceil,bar,narrow,mbar,mceilbar --split unseen --episodes 2 --seed 0 --json out/demo/eval_unseen.json
	$(BIN)/dwmp collect --policy teacher --scenes ceil,bar,narrow,mbar,mceilbar --split seen --episodes 10 --seed 0 \
	  --root datasets --repo-id local/demo_teacher --workers 2 $$( [ -d $(DEMO_DATASET) ] && echo --resume )
	$(BIN)/dwmp dataset validate $(DEMO_DATASET)
	$(BIN)/dwmp dataset info $(DEMO_DATASET)
	$(BIN)/dwmp pretrain --dataset $(DEMO_DATASET) --out $(DEMO_RUN) --model dwmp --steps 150 --batch 8 --seq-len 24 \
	  --val-every 150 --ckpt-every 50 --val-windows 16 $$( [ -f $(DEMO_RUN)/last.pt ] && echo --resume )
	$(BIN)/dwmp eval-wm --checkpoint $(DEMO_RUN) --dataset $(DEMO_DATASET) --windows 32 --json out/demo/eval_wm.json
	$(BIN)/dwmp inspect episode --dataset $(DEMO_DATASET) --episode 0 --checkpoint $(DEMO_RUN) --save out/demo/inspect_episode0.rrd
	$(BIN)/dwmp finetune-student --teacher-dataset $(DEMO_DATASET) --world-model $(DEMO_RUN) --out $(DEMO_STUDENT) \
	  --iterations 2 --episodes-per-iter 4 --envs 4 --policy-steps 20 --bc-warmup-steps 40 --wm-steps 5 --eval-every 2 --eval-episodes 1 \
	  --max-episode-s 10 $$( [ -f $(DEMO_STUDENT)/last.pt ] && echo --resume )
	$(BIN)/dwmp eval --policy student:$(DEMO_STUDENT) --scenes ceil,bar,narrow,mbar,mceilbar --split unseen --episodes 1 \
	  --seed 0 --json out/demo/eval_student.json
	$(BIN)/dwmp export-onnx --student $(DEMO_STUDENT) --out out/demo/student.onnx
	@echo "open the inspection with: $(BIN)/rerun out/demo/inspect_episode0.rrd   (or: dwmp inspect episode ... --serve)"

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Two test processes, a test file each at a time (its module fixtures built once): the suite's tests
# are mostly one-core (one torch thread, see tests/conftest.py) and this machine has two.
TEST_WORKERS ?= 2

test: lint assets
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: assets
	$(BIN)/python benchmarks/sim_speed.py
	$(BIN)/python benchmarks/teacher_eval.py
	$(BIN)/python benchmarks/teacher_eval.py --policy teacher+bar_wip --results benchmarks/results/teacher_eval_bar_wip.json
	$(BIN)/python benchmarks/sim_speed.py --policy teacher+bar_wip --results benchmarks/results/sim_speed_bar_wip.json
	$(BIN)/python benchmarks/collect_speed.py
	$(BIN)/python benchmarks/sampler_speed.py
	$(BIN)/python benchmarks/world_model_speed.py --dataset $(DEMO_DATASET)
	$(BIN)/python benchmarks/mcap_import_speed.py
	$(BIN)/python benchmarks/inspect_speed.py
	$(BIN)/python benchmarks/report.py   # RESULTS.md tables from benchmarks/results/*.json

clean:
	rm -rf $(VENV) .pytest_cache out runs/demo_wm runs/demo_student
