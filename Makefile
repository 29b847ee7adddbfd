# One command each: serve, test, train, export, bench. Every target installs what it needs into .venv.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
HOST    ?= 127.0.0.1
PORT    ?= 8000
MODEL   ?= artifacts/diffreg-pc2pc-0.1.0
CKPT    ?= models/checkpoints/diffreg-pc2pc-0.1.0.pt

.PHONY: serve test test-all train export bench golden install-service install-dev system-deps clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install-service: $(BIN)/python
	$(BIN)/pip install -q -e '.[service]'

install-dev: $(BIN)/python
	$(BIN)/pip install -q -e '.[train,test]'

serve: install-service            ## serve the committed model on 127.0.0.1:8000
	DIFFREG_MODEL_DIR=$(MODEL) $(BIN)/python -m service --host $(HOST) --port $(PORT)

system-deps:                      ## nginx + docker-compose for the deployment tests (Debian, as root)
	@if ! command -v nginx >/dev/null 2>&1 && [ ! -x /usr/sbin/nginx ] || ! command -v docker-compose >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx docker-compose >/dev/null; \
	  else echo "note: nginx/docker-compose missing and not root: those deployment tests will skip"; fi; \
	fi

test: install-dev system-deps     ## the CI test command (everything but @slow)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: install-dev
	$(BIN)/python -m pytest -q

train: install-dev                ## regenerate data, train the committed model (about 75 min on 2 cores)
	$(BIN)/python -m models.train

export: install-dev               ## checkpoint -> ONNX graphs + manifest (with parity check)
	$(BIN)/python export/export_onnx.py --checkpoint $(CKPT) --out $(MODEL) \
	  --set pose.ransac_iterations=50000 --set pose.min_confidence=0.0

golden: install-dev               ## regenerate the tiny golden test artifacts (review the diff like code)
	$(BIN)/python export/export_onnx.py --tiny-random --out tests/golden/tiny
	$(BIN)/python tests/golden/make_cases.py

bench: install-dev                ## bench/rigid.py -> bench/results/rigid.json + png (needs open3d)
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python bench/rigid.py

clean:
	rm -rf $(VENV) runs cache .pytest_cache
