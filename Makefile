# The two front-door commands: `make demo` (the main job end to end on the synthetic set)
# and `make test`. Both create .venv and install the project on first use.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
DATAROOT ?= data/nuscenes
OUT ?= outputs

.PHONY: install demo result test lint clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# the local CPU wheel; an unpinned torch would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $@

CONFIG ?= tiny
STORE_TRAIN := cache/v1.0-mini-mini_train-$(CONFIG).zarr
STORE_VAL := cache/v1.0-mini-mini_val-$(CONFIG).zarr
# the training budget, chosen from the measured mAP against training minutes (README)
DEMO_EPOCHS ?= 6

demo: install
	$(BIN)/wysiwyg simulate --dataroot $(DATAROOT) --version v1.0-mini --seed 0 --overwrite --quiet \
		--preview $(OUT)/simulate_preview.png
	$(BIN)/wysiwyg preprocess --split train --workers 2 --dataroot $(DATAROOT) --config $(CONFIG) --overwrite
	$(BIN)/wysiwyg preprocess --split val --workers 2 --dataroot $(DATAROOT) --config $(CONFIG) --overwrite
	rm -rf runs/demo
	$(BIN)/wysiwyg train --config $(CONFIG) --store $(STORE_TRAIN) --out runs/demo --epochs $(DEMO_EPOCHS) \
		--workers 1 --quiet
	$(BIN)/wysiwyg evaluate --run runs/demo --store $(STORE_VAL) --no-curves
	$(BIN)/wysiwyg inspect --store $(STORE_VAL) --run runs/demo --out $(OUT)/inspect
	@echo
	@echo "summary (AP in %; the demo trains $(DEMO_EPOCHS) epochs on 320 synthetic samples):"
	@$(BIN)/wysiwyg compare runs/demo --name demo --out $(OUT)/demo_compare.png
	@echo
	@echo "dataset:        $(DATAROOT) (synthetic v1.0-mini, 10 scenes)"
	@echo "preview:        $(OUT)/simulate_preview.png"
	@echo "stores:         $(STORE_TRAIN) (with the object database), $(STORE_VAL)"
	@echo "training run:   runs/demo (config.json, metrics.jsonl, checkpoint_last.pt)"
	@echo "evaluation:     runs/demo/eval-mini_val (results_nusc.json, metrics.json, metrics_table.txt, visibility.json)"
	@echo "inspect:        $(OUT)/inspect/ (predictions.png, instantaneous.png, temporal.png, bev.png, summary.txt)"
	@echo "README pictures: $(BIN)/python docs/make_pictures.py $(OUT)/inspect"

# The README's result: the tiny config as two-stream (paper Table 4 row a: early fusion, drilling)
# and as vanilla PointPillars (row k: no visibility, naive pasting), both multi-frame, on a
# 40-scene synthetic trainval set. The two runs train side by side, one core each (about 1 h 10
# min in all on 2 cores) and the comparison goes to $(OUT)/result_compare.png and .md. A quick
# check of the chain: make result RESULT_SCENES=3 RESULT_EPOCHS=1 RESULT_RUNS=runs/result-check
RESULT_SCENES ?= 40
RESULT_EPOCHS ?= 5
RESULT_DATAROOT ?= data/sim-trainval$(RESULT_SCENES)
RESULT_RUNS ?= runs/result
RESULT_TRAIN := cache/$(notdir $(RESULT_DATAROOT))-train-tiny.zarr
RESULT_VAL := cache/$(notdir $(RESULT_DATAROOT))-val-tiny.zarr
ONE_CORE := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1

# The tables are written last, so their presence means a finished dataset; the stores and
# the runs resume, so `make result` picks up where a stopped one left off.
$(RESULT_DATAROOT)/v1.0-trainval/map.json: | install
	$(BIN)/wysiwyg simulate --dataroot $(RESULT_DATAROOT) --version v1.0-trainval --scenes $(RESULT_SCENES) --seed 1 --quiet

result: install $(RESULT_DATAROOT)/v1.0-trainval/map.json
	$(BIN)/wysiwyg preprocess --split train --workers 2 --dataroot $(RESULT_DATAROOT) --config tiny \
		--store $(RESULT_TRAIN)
	$(BIN)/wysiwyg preprocess --split val --workers 2 --dataroot $(RESULT_DATAROOT) --config tiny \
		--store $(RESULT_VAL)
	$(ONE_CORE) $(BIN)/wysiwyg train --config tiny --store $(RESULT_TRAIN) --out $(RESULT_RUNS)/two-stream \
		--fusion early --augment drilling --epochs $(RESULT_EPOCHS) --resume --quiet & first=$$!; \
	$(ONE_CORE) $(BIN)/wysiwyg train --config tiny --store $(RESULT_TRAIN) --out $(RESULT_RUNS)/vanilla \
		--fusion none --augment naive --epochs $(RESULT_EPOCHS) --resume --quiet & second=$$!; \
	wait $$first && wait $$second
	$(BIN)/wysiwyg evaluate --run $(RESULT_RUNS)/two-stream --store $(RESULT_VAL)
	$(BIN)/wysiwyg evaluate --run $(RESULT_RUNS)/vanilla --store $(RESULT_VAL)
	$(BIN)/wysiwyg compare $(RESULT_RUNS)/two-stream $(RESULT_RUNS)/vanilla --out $(OUT)/result_compare.png

test: install
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) $(OUT) cache runs inspect
