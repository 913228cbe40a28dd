# dm4d developer entry points. `make setup` then `make test`; `make demo` runs the main job.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=

.PHONY: setup test lint fmt typecheck imports pytest schema demo demo-local bench clean

$(BIN)/dm4d: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q "$(TORCH_SPEC)"
	$(BIN)/pip install -q -e '.[dev]'
	touch $(BIN)/dm4d

setup: $(BIN)/dm4d

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

fmt: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: setup
	$(BIN)/mypy

imports: setup
	$(BIN)/lint-imports

pytest: setup
	$(BIN)/pytest $(PYTEST_ARGS)

test: lint imports typecheck pytest

# The pipeline settings' JSON schema the service reads its job options from (after a change
# to pipeline/config*.py; tests/api_schema fails while it is stale).
schema: setup
	$(BIN)/python -c 'import json; from pipeline.config import settings_schema; \
	  print(json.dumps(settings_schema(), indent=1, sort_keys=True))' > api_schema/pipeline_settings.json

# The main job: a synthetic clip through the whole pipeline (preview preset, CPU), then the
# result files copied to out/. Re-running skips the finished stages.
DEMO_JOB := out/job
DEMO_FILES := result.usdc result_thumbnail.png result.usdz result.glb preview.mp4 poster.png

# The main job on the embedded defaults: start a private Redis + API + worker, upload the
# synthetic video over HTTP, stream progress, download the result into out/, stop.
demo: setup
	$(BIN)/dm4d synth twist --out out/twist --frames 16 --res 256
	$(BIN)/dm4d serve --port 0 --data-dir out/service --demo out/twist/ref.mp4 --demo-out out/download
	cp -f out/download/export/* out/
	$(BIN)/dm4d inspect out/result.usdc --no-validate
	@echo "demo: out/result.usdc, out/result.glb, out/preview.mp4 (service data in out/service)"

# The same pipeline without the service: dm4d run in a job folder.
demo-local: setup
	$(BIN)/dm4d synth twist --out out/twist --frames 16 --res 256
	$(BIN)/dm4d run out/twist/ref.mp4 --out $(DEMO_JOB) --preset preview
	cd $(DEMO_JOB)/export && cp -f $(DEMO_FILES) $(CURDIR)/out/
	$(BIN)/dm4d inspect out/result.usdc --no-validate
	@echo "demo-local: out/result.usdc, out/result.glb, out/preview.mp4 (job folder $(DEMO_JOB))"

bench: setup
	$(BIN)/python bench/render.py

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache .mypy_cache
