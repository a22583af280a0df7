# Sideview: `make serve` and `make test` work on a fresh clone with only python3 installed.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PORT   ?= 8000
VALIDATOR := tools/gltf-validator
VIEWER := viewer

.PHONY: serve test openapi openapi-check worker bench examples clean validator viewer viewer-deps

# (Re)create the virtual environment when it is missing or older than pyproject.toml.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

serve: $(STAMP)
	$(PY) -m uvicorn service.app:app --host 0.0.0.0 --port $(PORT)

worker: $(STAMP)
	$(PY) -m service.worker

# The Khronos glTF validator (npm package gltf-validator), installed from its lock file.
$(VALIDATOR)/node_modules/.installed: $(VALIDATOR)/package.json $(VALIDATOR)/package-lock.json
	npm ci --silent --no-audit --no-fund --prefix $(VALIDATOR)
	@touch $@

validator: $(VALIDATOR)/node_modules/.installed

# The viewer's bundle (service/static/viewer) is committed, so `make serve` needs no node;
# edit viewer/src, then `make viewer` and commit the bundle (a test checks it is up to date).
$(VIEWER)/node_modules/.installed: $(VIEWER)/package.json $(VIEWER)/package-lock.json
	npm ci --silent --no-audit --no-fund --prefix $(VIEWER)
	@touch $@

viewer-deps: $(VIEWER)/node_modules/.installed

viewer: viewer-deps
	npm run --silent --prefix $(VIEWER) build

openapi: $(STAMP)
	$(PY) -m service.openapi --write openapi/openapi.json

openapi-check: $(STAMP)
	$(PY) -m service.openapi --check openapi/openapi.json

test: $(STAMP) validator viewer-deps openapi-check
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench.bench_lines

examples: $(STAMP)
	$(PY) -m pipeline.simulate --seed 7 --offset 3000,0 --size 1024x1024 --format png --out examples
	$(PY) -m pipeline.simulate --seed 7 --offset 5000,0 --size 320x320 --format tiff --style blocks --out examples/tiff320

clean:
	rm -rf $(VENV) .pytest_cache $(VALIDATOR)/node_modules $(VIEWER)/node_modules
