# mfsgen developer and user entry points. Everything runs inside .venv, created on first use.
PYTHON ?= python3
# ONNX Runtime: cpu, or gpu on CUDA machines (onnxruntime-gpu replaces onnxruntime: never both).
RUNTIME ?= cpu
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN    := $(BIN)/mfsgen run

.PHONY: venv demo test lint bench table1-tiny clean coco2017 mapillary_vistas ade20k diw diode kitti_raw_left mfs baselines builtin-model

# torch==2.13.0 is installed first, on its own: a bare torch requirement on a machine without it
# pulls a multi-GB CUDA build. The pipeline itself does not need torch; the loader extra does.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[torch,dask,ray,dev]"
	if [ "$(RUNTIME)" = gpu ]; then $(BIN)/python -m pip uninstall --quiet -y onnxruntime && $(BIN)/python -m pip install --quiet onnxruntime-gpu; fi
	touch $(STAMP)

venv: $(STAMP)

demo: venv
	$(RUN) manifests/demo.yaml
	$(BIN)/mfsgen preview out/demo --output out/demo/preview.png
	@echo "Demo output is in out/demo: shards in out/demo/shards, index in out/demo/index.parquet, a look at the samples in out/demo/preview.png."

test: venv
	$(BIN)/python -m pytest -q

# What CI checks before the tests (the same tools run as pre-commit hooks).
lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: venv
	$(BIN)/python bench/bench_synthesis.py
	$(BIN)/python bench/bench_fill.py
	$(BIN)/python bench/bench_views.py --parts
	$(BIN)/python bench/bench_views.py --encoder libdeflate
	$(BIN)/python bench/bench_inpaint_model.py --repeats 1
	$(BIN)/python bench/bench_depth.py
	$(BIN)/python bench/bench_confidence.py
	$(BIN)/python bench/bench_depth_real.py
	$(BIN)/python bench/bench_encode.py
	$(BIN)/python bench/bench_pipeline.py
	$(BIN)/python bench/bench_loader.py
	$(BIN)/python bench/bench_jitter.py
	$(BIN)/python bench/bench_export.py
	$(BIN)/python bench/bench_ray.py
	$(BIN)/python bench/bench_index_digest.py
	$(BIN)/python bench/bench_against.py --size 640x480
	$(BIN)/python bench/bench_against.py --size 640x480 --encoder libdeflate

# A smoke-scale Table 1 on a CPU (minutes): every pipeline's data, the same training budget each,
# evaluated on the real Middlebury Motorcycle pair; writes out/table1-tiny/ (docs/evaluation.md).
table1-tiny: venv
	$(BIN)/python scripts/table1_tiny.py

# Regenerates mfsgen/depth/data/builtin_depth.onnx from its script (the file is committed).
builtin-model: venv
	$(BIN)/python scripts/build_builtin_model.py

# Source datasets: pass the dataset root, e.g. `make coco2017 COCO_ROOT=/data/coco`.
coco2017 mapillary_vistas ade20k diw diode kitti_raw_left mfs: venv
	$(RUN) manifests/$@.yaml

# The paper's comparison generators over one source, each into its own folder:
# `make baselines SOURCE=coco2017 COCO_ROOT=/data/coco` writes out/coco2017_affine, ..._svsm.
BASELINES := affine pasted_shapes superpixels svsm
baselines: venv
	@test -n "$(SOURCE)" || { echo "make baselines: set SOURCE to a manifest name, e.g. SOURCE=coco2017" >&2; exit 2; }
	for pipeline in $(BASELINES); do \
		$(RUN) manifests/$(SOURCE).yaml --pipeline $$pipeline --out $${MFSGEN_OUT:-out}/$(SOURCE)_$$pipeline || exit 1; \
	done

clean:
	rm -rf out .pytest_cache
