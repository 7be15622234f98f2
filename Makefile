# The two front-door commands: `make demo` (the main job end to end on the synthetic set)
# and `make test`. Both create .venv and install the project on first use.
THIS_MAKEFILE := $(abspath $(firstword $(MAKEFILE_LIST)))
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
DATAROOT ?= data/nuscenes
OUT ?= outputs

.PHONY: install demo demo-center result test lint clean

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
# the training budget, chosen from the measured mAP against training minutes (bench/HISTORY.md)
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

# The center head trained as the demo trains the anchor heads, on the demo's stores (made first
# by `make demo` when they are missing), then the two side by side. DEMO_CENTER_FLAGS: more
# `wysiwyg train` options, e.g. --release-recipe.
DEMO_CENTER_FLAGS ?=
demo-center: install
	@test -f $(STORE_VAL)/zarr.json || $(MAKE) -f $(THIS_MAKEFILE) demo
	rm -rf runs/demo-center
	$(BIN)/wysiwyg train --config center_$(CONFIG) --store $(STORE_TRAIN) --out runs/demo-center \
		--epochs $(DEMO_EPOCHS) --workers 1 --quiet $(DEMO_CENTER_FLAGS)
	$(BIN)/wysiwyg evaluate --run runs/demo-center --store $(STORE_VAL) --no-curves
	@test -d runs/demo/eval-mini_val && $(BIN)/wysiwyg compare runs/demo runs/demo-center --name "anchor (tiny)" \
		--name "center (center_tiny)" --out $(OUT)/demo_center_compare.png || true

# The README's result, a protocol: seven rows on a synthetic trainval set. Three of the tiny
# config's anchor heads: (a) two-stream (paper Table 4 row a: early fusion, drilling), (k) vanilla
# PointPillars (row k: no visibility, naive pasting, two thirds of the widths), (w) the width
# control (vanilla as wide as the two-stream network, within 1 % of its parameters). Four of the
# center head (center_tiny): (c) two-stream as (a) and (cv) vanilla as wide as (c) with naive
# pasting, both with the center recipe (class-balanced list, all ten classes pasted, global
# rotation and scaling), and (cr), (cvr) the same two with the release's recipe (flips, three
# classes). RESULT_ROWS picks some of them. Three seeds per row (the model's initialisation, the
# data order and the augmentation draws; the same simulated set), the same step budget for every
# run; two trainings at a time (make -j2), one core each. Every stage leaves a file behind that
# make checks: a finished dataset, store, training or evaluation is never redone, a stopped
# training resumes from its last checkpoint. A quick check of the chain:
# make result RESULT_SCENES=3 RESULT_STEPS=20 RESULT_RUNS=runs/result-check
RESULT_SCENES ?= 30
RESULT_STEPS ?= 1000
RESULT_SEEDS ?= 0 1 2
RESULT_ROWS ?= a k w c cv cr cvr
RESULT_DATAROOT ?= data/sim-trainval$(RESULT_SCENES)
RESULT_RUNS ?= runs/result
RESULT_TRAIN := cache/$(notdir $(RESULT_DATAROOT))-train-tiny.zarr
RESULT_VAL := cache/$(notdir $(RESULT_DATAROOT))-val-tiny.zarr
ROW_a := --config tiny --fusion early --augment drilling
ROW_k := --config tiny --fusion none --augment naive
ROW_w := --config tiny --fusion none --augment naive --vanilla-width 1.0
ROW_c := --config center_tiny --fusion early --augment drilling
ROW_cv := --config center_tiny --fusion none --augment naive --vanilla-width 1.0
ROW_cr := --config center_tiny --fusion early --augment drilling --release-recipe
ROW_cvr := --config center_tiny --fusion none --augment naive --vanilla-width 1.0 --release-recipe
# (c) without one part of its recipe each (make result RESULT_ROWS="cnb cng cnt" RESULT_SEEDS=0 OUT=outputs/ablation)
ROW_cnb := $(ROW_c) --no-class-balanced
ROW_cng := $(ROW_c) --no-sample-groups
ROW_cnt := $(ROW_c) --no-global-transform
NAME_a := two-stream (a)
NAME_k := vanilla (k)
NAME_w := width control (w)
NAME_c := center (c)
NAME_cv := center vanilla (cv)
NAME_cr := center, release recipe (cr)
NAME_cvr := center vanilla, release recipe (cvr)
NAME_cnb := (c) without class balancing
NAME_cng := (c) pasting three classes
NAME_cnt := (c) without rotation and scaling
ONE_CORE := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
RESULT_EVALS := $(foreach r,$(RESULT_ROWS),$(foreach s,$(RESULT_SEEDS),$(RESULT_RUNS)/$(r)-seed$(s)/evaluated))
comma := ,
row_runs = $(subst $(eval) ,$(comma),$(foreach s,$(RESULT_SEEDS),$(RESULT_RUNS)/$(1)-seed$(s)))

# The tables are written last, so their presence means a finished dataset.
$(RESULT_DATAROOT)/v1.0-trainval/map.json: | install
	$(BIN)/wysiwyg simulate --dataroot $(RESULT_DATAROOT) --version v1.0-trainval --scenes $(RESULT_SCENES) --seed 1 --quiet

# A store marks each sample complete as it is written; a finished one is opened and left alone.
$(RESULT_TRAIN).done: $(RESULT_DATAROOT)/v1.0-trainval/map.json
	$(BIN)/wysiwyg preprocess --split train --workers 2 --dataroot $(RESULT_DATAROOT) --config tiny --store $(RESULT_TRAIN)
	touch $@
$(RESULT_VAL).done: $(RESULT_DATAROOT)/v1.0-trainval/map.json
	$(BIN)/wysiwyg preprocess --split val --workers 2 --dataroot $(RESULT_DATAROOT) --config tiny --store $(RESULT_VAL)
	touch $@

# <row>-seed<N>: the row's flags and the seed from the folder's name
$(RESULT_RUNS)/%/trained: | $(RESULT_TRAIN).done
	$(ONE_CORE) $(BIN)/wysiwyg train --store $(RESULT_TRAIN) --out $(RESULT_RUNS)/$* \
		$(ROW_$(firstword $(subst -seed, ,$*))) --seed $(lastword $(subst -seed, ,$*)) \
		--steps $(RESULT_STEPS) --resume --quiet
	touch $@
$(RESULT_RUNS)/%/evaluated: $(RESULT_RUNS)/%/trained | $(RESULT_VAL).done
	$(ONE_CORE) $(BIN)/wysiwyg evaluate --run $(RESULT_RUNS)/$* --store $(RESULT_VAL) --no-curves
	touch $@

result: install
	$(MAKE) -f $(THIS_MAKEFILE) $(RESULT_TRAIN).done $(RESULT_VAL).done
	$(MAKE) -f $(THIS_MAKEFILE) -j2 $(RESULT_EVALS)
	$(BIN)/wysiwyg compare $(foreach r,$(RESULT_ROWS),--row "$(NAME_$(r))=$(call row_runs,$(r))") \
		--out $(OUT)/result_compare.png

.PRECIOUS: $(RESULT_RUNS)/%/trained $(RESULT_RUNS)/%/evaluated

# The suite's files on two processes: a cold run is mostly numba compiling kernels, one core a
# process (bench/README.md). TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) $(OUT) cache runs inspect
