# phenocli: `make demo` runs the chain on the sample data, `make test` runs the tests.
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help
MAKEFLAGS += --warn-undefined-variables --no-builtin-rules

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PHENO  := $(BIN)/pheno
WORK   ?= work
SAMPLE := sample_data
SCENES := orchard greenhouse
STAMP  := $(VENV)/.installed

.PHONY: help setup sample-data demo test lint bench bench-farms bench-learned bench-nerf clean season season-cluster
.SECONDARY:  # keep the chain's intermediate files

help: ## Show the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  %-12s %s\n", $$1, $$2}'

setup: $(STAMP) ## Create .venv and install phenocli with its test and workflow extras

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (open3d needs it)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "warning: open3d needs the system library libusb-1.0: sudo apt-get install libusb-1.0-0" >&2; \
	  fi; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch 2.13.0 first: on machines that keep its CPU wheel on disk this avoids a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,workflow]'
	touch $@

sample-data: setup ## Regenerate sample_data/ (deterministic) with the recipes' settings
	for s in $(SCENES); do \
	  rm -rf $(SAMPLE)/$$s; $(PHENO) synth $(SAMPLE)/$$s --config recipes/sample-$$s.toml -q; \
	done
	du -sh $(SAMPLE)/*/

demo: setup $(foreach s,$(SCENES),$(WORK)/$(s)/plan.json $(WORK)/$(s)/scene/scene.json) ## Run the chain on the sample data into work/
	@echo "demo outputs in $(WORK)/: maps, instances, graphs, grids, plans, posed frames, NeRFs, meshes, scenes"

# site settings (robot size, camera radius, ...) live in recipes/<scene>.toml when the defaults do not fit
site = $(if $(wildcard recipes/$*.toml),--config recipes/$*.toml)

# The chain, one rule per step, so `make demo` redoes only what changed.
$(WORK)/%/map.ply: $(SAMPLE)/%/survey.bag | $(STAMP)
	$(PHENO) map $< -o $@ --preview $(WORK)/$*/map.png -q

$(WORK)/%/instances.json: $(WORK)/%/map.ply
	$(PHENO) detect $< -o $@ --preview $(WORK)/$*/instances.png -q
	$(PHENO) eval detect $@ --truth $(SAMPLE)/$* -o $(WORK)/$*/detect_eval.json -q

$(WORK)/%/graph.json: $(WORK)/%/instances.json
	$(PHENO) graph $< -o $@ --preview $(WORK)/$*/graph.png -q

$(WORK)/%/traverse.npz: $(WORK)/%/map.ply
	$(PHENO) traverse $< -o $@ --obstacles $(WORK)/$*/obstacles.geojson --preview $(WORK)/$*/traverse.png -q

$(WORK)/%/plan.json: $(WORK)/%/graph.json $(WORK)/%/traverse.npz
	$(PHENO) plan $< --traverse $(word 2,$^) --all -o $@ --baseline --bag $(WORK)/$*/plan.bag $(site) -q

# frames of each detected plant from the phenotyping bag, and their camera poses from odometry
$(WORK)/%/poses.done: $(SAMPLE)/%/phenotyping.bag $(WORK)/%/instances.json
	rm -rf $(WORK)/$*/plants
	$(PHENO) extract-frames $< -o $(WORK)/$*/plants --instances $(word 2,$^) --max-frames 60 $(site) -q
	for p in $(WORK)/$*/plants/plant_*; do $(PHENO) pose $$p -q; done
	touch $@

# a NeRF and a mesh for each plant the robot circled (at least MIN_VIEWS frames): the CPU preset
# for NERF_STEPS steps (about 3 CPU-minutes a plant; `make demo NERF_PRESET=quick NERF_STEPS=300`
# for a faster, rougher run). NERF_JOBS plants at once, NERF_THREADS torch threads each: on 2 cores
# two one-thread runs side by side take half the time of one after the other, where a second
# thread in one run took a second core's CPU for about no gain in wall time (the mesh's torch
# queries keep to NERF_THREADS too, through OMP_NUM_THREADS).
MIN_VIEWS ?= 40
NERF_PRESET ?= cpu
NERF_STEPS ?= 600
NERF_JOBS ?= 2
NERF_THREADS ?= 1
$(WORK)/%/meshes.done: $(WORK)/%/poses.done
	rm -rf $(WORK)/$*/nerf $(WORK)/$*/mesh
	for p in $(WORK)/$*/plants/plant_*; do \
	  if [ "$$(ls $$p/images | wc -l)" -ge $(MIN_VIEWS) ]; then echo $${p##*/}; fi; \
	done | xargs -r -P $(NERF_JOBS) -I{} sh -c 'set -e; id={}; export OMP_NUM_THREADS=$(NERF_THREADS); \
	  $(PHENO) train-nerf $(WORK)/$*/plants/$$id/transforms.json -o $(WORK)/$*/nerf/$$id --preset $(NERF_PRESET) \
	    --steps $(NERF_STEPS) --threads $(NERF_THREADS) --instances $(WORK)/$*/instances.json -q; \
	  $(PHENO) mesh $(WORK)/$*/nerf/$$id -o $(WORK)/$*/mesh/$$id --instances $(WORK)/$*/instances.json \
	    --plant $${id#plant_} --map $(WORK)/$*/map.ply --resolution 192 --texture-size 1024 -q; \
	  $(PHENO) eval mesh $(WORK)/$*/mesh/$$id --truth $(SAMPLE)/$* -o $(WORK)/$*/mesh/$$id.eval.json -q'
	touch $@

$(WORK)/%/scene/scene.json: $(WORK)/%/meshes.done
	$(PHENO) scene --map $(WORK)/$*/map.ply --instances $(WORK)/$*/instances.json \
	  --meshes $(WORK)/$*/mesh --nerfs $(WORK)/$*/nerf -o $(WORK)/$*/scene -q

# A season of visits as a Snakemake workflow (workflow/Snakefile): the sample's two synthetic visits
# are made first (workflow/tools/make_visits.py), then the chain runs on them per visit and per plant,
# each visit is matched to the farm registry and the trait series is drawn. SEASON_CORES=1 for one core.
SEASON ?= recipes/season-sample.yaml
SEASON_CORES ?= all
SNAKEMAKE = PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/snakemake -s workflow/Snakefile --configfile $(SEASON)

season: setup ## Run the Snakemake workflow on the two-visit sample season into work/season/
	$(BIN)/python workflow/tools/make_visits.py $(SEASON)
	$(SNAKEMAKE) --profile workflow/profiles/local --cores $(SEASON_CORES)

season-cluster: setup ## The same through Snakemake's generic cluster executor (local submit script) into work/season-cluster/
	$(BIN)/python workflow/tools/make_visits.py $(SEASON)
	$(SNAKEMAKE) --profile workflow/profiles/cluster-generic --config work=work/season-cluster

test: setup ## Run the tests
	$(BIN)/pytest -q

lint: setup ## ruff and mypy
	$(BIN)/ruff check phenocli tests bench
	$(BIN)/mypy

# every benchmark makes or finds its own inputs; the ones that need ../shared/data skip with a line
bench: setup ## Benchmarks (print tables; medians); the 30-farm matrix is `make bench-farms`, the NeRF one `make bench-nerf`
	$(BIN)/python bench/bench_map.py
	$(BIN)/python bench/bench_detect.py
	$(BIN)/python bench/bench_canopy.py
	$(BIN)/python bench/bench_traverse.py
	$(BIN)/python bench/bench_plan.py
	$(BIN)/python bench/bench_frames.py
	$(BIN)/python bench/bench_mesh.py
	$(BIN)/python bench/bench_farms.py --quick

bench-farms: setup ## The farm matrix: 30 drawn farms through map, detect, graph, traverse, plan (about 11 min on 2 cores)
	nice -n 10 $(BIN)/python bench/bench_farms.py --farms 30 --work $(WORK)/farms

bench-learned: setup ## Learned vs classical vs fused detection on unseen drawn farms and the real plots
	nice -n 10 $(BIN)/python bench/bench_learned.py

bench-nerf: setup ## NeRF: PSNR/SSIM over time on the plant datasets (long: minutes of training per run)
	nice -n 10 $(BIN)/python bench/bench_nerf.py

model: setup ## Remake the shipped learned detector (phenocli/perception/learned/default.pt; ~52 CPU-min of training)
	nice -n 10 $(PHENO) train-detector -o phenocli/perception/learned/default.pt --config recipes/detector.toml --steps 8000

clean: ## Remove work/ (not the venv)
	rm -rf $(WORK)
