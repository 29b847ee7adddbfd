# One command each: serve, test, train, export, bench. Every target installs what it needs into .venv.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
HOST    ?= 127.0.0.1
PORT    ?= 8000
MODEL   ?= artifacts/diffreg-pc2pc-0.2.0
CKPT    ?= models/checkpoints/diffreg-pc2pc-0.2.0.pt

.PHONY: serve test test-all train train-nonrigid train-i2c train-i2c-color train-depth export export-nonrigid export-i2c export-depth bench golden install-service install-dev system-deps clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install-service: $(BIN)/python
	$(BIN)/pip install -q -e '.[service]'

install-dev: $(BIN)/python
	$(BIN)/pip install -q -e '.[train,test]'

serve: install-service            ## serve the committed model on 127.0.0.1:8000
	DIFFREG_MODEL_DIR=$(MODEL) OPENBLAS_NUM_THREADS=$${OPENBLAS_NUM_THREADS:-1} $(BIN)/python -m service --host $(HOST) --port $(PORT)

system-deps:                      ## nginx, docker-compose, chromium for the deployment and browser tests (Debian, root)
	@if { ! command -v nginx >/dev/null 2>&1 && [ ! -x /usr/sbin/nginx ]; } || ! command -v docker-compose >/dev/null 2>&1 \
	    || ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx docker-compose chromium >/dev/null; \
	  else echo "note: nginx/docker-compose/chromium missing and not root: those tests will skip"; fi; \
	fi

test: install-dev system-deps     ## the CI test command (everything but @slow)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: install-dev
	$(BIN)/python -m pytest -q

train: install-dev                ## regenerate data, train the committed model (about 2 h on 2 cores), two phases:
	$(BIN)/python -m models.train --name pc2pc --steps 6000 --out runs/pc2pc
	$(BIN)/python -m models.train --name pc2pc-ft --init runs/pc2pc/last.pt --steps 9000 --lr 6e-4 --val-every 3000 \
	  --overwrite

train-nonrigid: install-dev       ## mode=nonrigid: generate 600 deforming sequences, train from the rigid checkpoint
	$(BIN)/python -m models.train --variant nonrigid --init $(CKPT) --steps 5000 --scenes 600 --lr 6e-4 \
	  --warmup 200 --val-every 1000 --val-steps 1 --rollout 0.5 --overwrite

export-nonrigid: install-dev      ## non-rigid checkpoint 0.1.0 -> artifacts/diffreg-nonrigid-0.1.1 (S=1, tuned threshold, anchor refinement)
	$(BIN)/python export/export_onnx.py --checkpoint models/checkpoints/diffreg-nonrigid-0.1.0.pt \
	  --out artifacts/diffreg-nonrigid-0.1.1 --set diffusion.num_inference_steps=1 --set flow.match_threshold=0.05 \
	  --set flow.refine=true --set version=0.1.1

train-i2c: install-dev            ## mode=image_to_cloud RGB-only model: 3,000 rendered RGB-D samples, train from scratch
	$(BIN)/python -m models.train_i2c --threads 1 --steps 6000 --samples 3000 --nce-weight 1.0 --aux-weight 1.0 \
	  --val-every 1500 --ckpt-every 250 --overwrite

train-i2c-color: install-dev      ## RGB-only colour model: 0.1.0 plus a cloud-colour encoder; 3,000, 6,000, 9,000 steps on 3,000 samples, 9,000 on 6,000, 9,000 on 9,000 (0.2.3), 9,000 on 12,000 (0.2.4), 9,000 on 15,000 (0.2.5)
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.1.0.pt --cloud-color --steps 3000 \
	  --lr 1e-3 --warmup 100 --val-every 1000 --name i2c-color --out runs/i2c-color --version 0.2.0 --threads 2 --overwrite
	$(BIN)/python -m models.train_i2c --init runs/i2c-color/diffreg-i2c-0.2.0.pt --cloud-color --steps 6000 \
	  --lr 6e-4 --warmup 200 --val-every 3000 --name i2c-color-ft --version 0.2.0 --threads 2 --overwrite
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.2.0.pt --cloud-color --steps 9000 \
	  --lr 4e-4 --warmup 200 --val-every 3000 --name i2c-color-ft2 --version 0.2.1 --threads 2 --workers 2 --overwrite
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.2.1.pt --cloud-color --samples 6000 --steps 9000 \
	  --lr 3e-4 --warmup 200 --val-every 3000 --name i2c-color-ft3 --version 0.2.2 --threads 2 --workers 2 --overwrite
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.2.2.pt --cloud-color --samples 9000 --steps 9000 \
	  --lr 2.5e-4 --warmup 200 --val-every 3000 --name i2c-color-ft4 --version 0.2.3 --threads 2 --workers 2 --overwrite
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.2.3.pt --cloud-color --samples 12000 --steps 9000 \
	  --lr 2e-4 --warmup 200 --val-every 3000 --name i2c-color-ft5 --version 0.2.4 --threads 2 --workers 2 --overwrite
	$(BIN)/python -m models.train_i2c --init models/checkpoints/diffreg-i2c-0.2.4.pt --cloud-color --samples 15000 --steps 9000 \
	  --lr 1.5e-4 --warmup 200 --val-every 3000 --name i2c-color-ft6 --version 0.2.5 --threads 2 --workers 2 --overwrite

export-i2c: install-dev           ## i2c colour checkpoint -> artifacts/diffreg-i2c-0.2.5 (S = 1, every mutual max)
	$(BIN)/python export/export_i2c.py --checkpoint models/checkpoints/diffreg-i2c-0.2.5.pt --out artifacts/diffreg-i2c-0.2.5 \
	  --set pose.min_confidence=0.0 --set diffusion.num_inference_steps=1

train-depth: install-dev          ## mode=image_to_cloud RGB-only depth net: render 1,500 rooms x 4 views, train from scratch
	$(BIN)/python -m models.train_depth --threads 2 --rooms 1500 --views 4 --steps 5000 --batch 12 --overwrite

export-depth: install-dev         ## depth checkpoint -> artifacts/diffreg-depth-0.1.0
	$(BIN)/python export/export_depth.py --checkpoint models/checkpoints/diffreg-depth-0.1.0.pt \
	  --out artifacts/diffreg-depth-0.1.0

export: install-dev               ## checkpoint -> ONNX graphs + manifest (with parity check) + calibration (2 fits)
	$(BIN)/python export/export_onnx.py --checkpoint $(CKPT) --out $(MODEL) \
	  --set pose.ransac_iterations=50000 --set pose.min_confidence=0.0 --set diffusion.num_inference_steps=1
	$(BIN)/python export/calibrate.py --model-dir $(MODEL) --threads 1
	$(BIN)/python export/calibrate.py --model-dir $(MODEL) --threads 1 --collect-with $(MODEL)/calibration.json

golden: install-dev               ## regenerate the tiny golden test artifacts (review the diff like code)
	$(BIN)/python export/export_onnx.py --tiny-random --out tests/golden/tiny
	$(BIN)/python export/export_onnx.py --tiny-random --variant nonrigid --out tests/golden/tiny-nonrigid
	$(BIN)/python export/export_i2c.py --tiny-random --set pose.min_confidence=0.0 --out tests/golden/tiny-i2c
	$(BIN)/python export/export_depth.py --tiny-random --out tests/golden/tiny-depth
	$(BIN)/python tests/golden/make_cases.py

bench: install-dev                ## every benchmark, as the committed bench/results/*.json were made (their meta.command), then the README tables
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python bench/rigid.py --real-motions 6
	$(BIN)/python bench/steps.py --pairs-per-split 15 --real-motions 1 --threads 1
	$(BIN)/python bench/steps_diagnosis.py --pairs-per-split 40
	$(BIN)/python bench/scaling.py --threads 1
	$(BIN)/python bench/trust.py --threads 1 --pairs 500 --seed-offset 600
	$(BIN)/python bench/trust.py --threads 1 --pairs 150 --seed-offset 500 --out bench/results/trust-scenes500.json
	$(BIN)/python bench/load.py --requests 1000
	$(BIN)/python bench/nonrigid.py --pairs-per-split 60 --steps 1 20 --threads 2 --timing-runs 7
	$(BIN)/python export/export_depth.py --checkpoint models/checkpoints/diffreg-depth-0.1.0.pt --out runs/diffreg-depth-0.1.0
	$(BIN)/python bench/image_to_cloud.py --threads 2 --depth-model-dir runs/diffreg-depth-0.1.0
	$(BIN)/python bench/i2c_lift_oracle.py --samples 20 --depth-model-dir runs/diffreg-depth-0.1.0
	$(BIN)/python bench/icp_methods.py --threads 1
	$(BIN)/python bench/icp_stop.py
	$(BIN)/python bench/rgbd_hypotheses.py
	$(BIN)/python bench/escalation.py --threads 1
	$(BIN)/python bench/real_timing.py
	if [ -f runs/cal-desc/rows.json ]; then $(BIN)/python bench/calibration_rows.py runs/cal-desc/rows.json; \
	else echo "bench/calibration_rows.py skipped: runs/cal-desc/rows.json comes from export/calibrate.py --rows-out"; fi
	$(BIN)/python bench/readme_examples.py
	$(BIN)/python bench/report.py

clean:
	rm -rf $(VENV) runs cache .pytest_cache
