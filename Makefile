# One entry point. Every target creates .venv and installs the project when it is missing.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export NO_ALBUMENTATIONS_UPDATE := 1
export HF_HUB_OFFLINE := 1
DEMO_DIR ?= runs/demo
PROOF_DIR ?= runs/proof

.PHONY: setup demo proof test lint format bench clean image

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -c constraints.txt -e '.[all]'
	touch $(STAMP)

setup: $(STAMP) ## create .venv and install the project with all extras

demo: $(STAMP) ## the main job on the embedded default (synthetic world), end to end
	$(BIN)/python -m benchmarks.demo --out $(DEMO_DIR)

proof: $(STAMP) ## the FUMET proof on the synthetic world (87.6 min on 2 CPU cores in the latest run; the issue budgets 90 min)
	$(BIN)/python -m benchmarks.fumet_proof --out $(PROOF_DIR) --report reports/fumet_proof

test: $(STAMP) ## lint and the whole test suite
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

IMAGE ?= lsp-serve:latest
# The service image with whichever builder exists (docker, podman, buildah); BUILD_ARGS for a digest.
image: ## build docker/Dockerfile.service (docker, podman or buildah)
	@if command -v docker >/dev/null; then b="docker build"; \
	elif command -v podman >/dev/null; then b="podman build"; \
	elif command -v buildah >/dev/null; then b="buildah bud"; \
	else echo "make image: no docker, podman or buildah on PATH" >&2; exit 1; fi; \
	set -x; $$b -f docker/Dockerfile.service -t $(IMAGE) $(BUILD_ARGS) .

clean:
	rm -rf $(VENV) runs .pytest_cache build
