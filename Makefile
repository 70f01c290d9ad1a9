# One Makefile for every command. `make demo` and `make test` work on a fresh machine:
# each creates the venv on first use.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-fast fuzz lint format typecheck openapi migrate serve bench harden harden-all bench-serve bench-map-real load clean

venv: $(STAMP)

# torch goes first, pinned: `torch==2.13.0` resolves to the CPU build on disk, whereas a
# transitive unpinned `torch` would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: venv
	$(BIN)/navloc demo

test: venv
	$(BIN)/pytest $(PYTEST_ARGS)

test-fast: venv
	$(BIN)/pytest -m 'not slow' $(PYTEST_ARGS)

# The deeper profile of tests/app/test_fuzz.py (CI runs it with a few examples per operation).
fuzz: venv
	NAVLOC_FUZZ_EXAMPLES=$${NAVLOC_FUZZ_EXAMPLES:-150} NAVLOC_FUZZ_RANDOM=1 \
		$(BIN)/pytest -q tests/app/test_fuzz.py --timeout 3600 $(PYTEST_ARGS)

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: venv
	$(BIN)/mypy app ml

openapi: venv
	$(BIN)/navloc openapi --out openapi/openapi.json

migrate: venv
	$(BIN)/alembic upgrade head

serve: venv
	$(BIN)/navloc serve

bench: venv
	$(BIN)/python bench/ingest.py

# Load (issue 19 part 5): 20 phones uploading beside apps, drivers and admins polling; p50/p99
# per request kind idle vs loaded, errors, lost/duplicated jobs -> bench/results/load.json.
load: venv
	$(BIN)/python bench/load.py $(LOAD_ARGS)

# Inference latency, uploads beside it, 1 vs 2 workers, torch vs onnxruntime (issue 17);
# BENCH_ARGS=--quick for a smoke run, --device cuda for the nets on a GPU.
bench-serve: venv
	$(BIN)/python bench/serve.py $(BENCH_ARGS)

# Maps from GPS, data sets x builders (issue 18) -> bench/results/map_real.{json,md};
# BENCH_ARGS=--quick for a smoke run. Reads ../shared/data/mapconstruction.
bench-map-real: venv
	$(BIN)/python bench/map_real.py $(BENCH_ARGS)

# The hardening figures (bench/results/harden.json): the parts CI does not run on every push
# (cut uploads, load, privacy); `make harden-all` measures every part.
harden: venv
	$(BIN)/python bench/harden.py

harden-all: venv
	$(BIN)/python bench/harden.py --parts all

clean:
	rm -rf var .pytest_cache .mypy_cache .ruff_cache
