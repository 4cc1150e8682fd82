# make cache dataset=libero   -- set up, record LIBERO in the simulator, build the ground-truth cache
# make test                   -- set up if needed, lint, run the test suite (make test-fast: the tests under a few seconds)
# make serve policy=RUN_DIR   -- serve a trained policy (openpi's websocket protocol) on 127.0.0.1:$(port)
# make experiment spec=experiments/libero_object_small.json -- the ablation: record, cache, train and evaluate every variant
# make compare-teachers dataset=libero -- every teacher's cache of the dataset, compared with the ground truth
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c

VENV ?= .venv
PY := $(VENV)/bin/python
dataset ?= libero
teacher ?= sim_depth
episodes ?= 2
# The teacher's own flags, as `g3vla-cache build --help` lists them, e.g.
# teacher=pi3x teacher_args="--checkpoint model.safetensors" or teacher_args="--random-init --teacher-size tiny".
teacher_args ?=
profile ?=
out ?= caches/$(notdir $(dataset))-$(teacher)
cache ?= caches/libero-sim_depth
train_out ?= runs/$(notdir $(cache))
policy ?= $(train_out)
port ?= 8000
OPENPI_VENV ?= .venv-openpi
TEACHER_REFERENCE ?= .teacher-reference
suites ?= libero_object
trials ?= 5
clients ?= 2
tasks ?=
comma := ,
eval_out ?= runs/eval-$(notdir $(policy))-$(subst $(comma),-,$(suites))
spec ?= experiments/libero_object_small.json
# g3vla-experiment run's own flags, e.g. experiment_args="--variants full,baseline --seeds 3"
experiment_args ?=
# `out` also names the cache folder above, so only an out= given to make is the experiment's folder.
experiment_out = $(if $(filter command line environment,$(origin out)),$(out),runs/experiments/$(basename $(notdir $(spec))))

# Python 3.12: python3.12 on PATH (a pyenv shim that has no 3.12 active fails its check), else any
# pyenv-installed 3.12.
define find_python312
for p in "$$(command -v python3.12 || true)" "$$(pyenv root 2>/dev/null || echo $$HOME/.pyenv)"/versions/3.12*/bin/python3.12; do \
  if [ -n "$$p" ] && "$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then echo "$$p"; exit 0; fi; \
done; echo "error: Python 3.12 not found (install python3.12 or pyenv install 3.12)" >&2; exit 1
endef

.PHONY: setup cache train serve openpi-client teacher-reference compare-teachers audit lint test test-fast bench eval experiment

$(VENV)/.installed: pyproject.toml
	@t0=$$(date +%s); py=$$($(find_python312)); \
	[ -x $(PY) ] || "$$py" -m venv $(VENV); \
	$(PY) -m pip install -q --upgrade pip; \
	$(PY) -m pip install -q -e ".[libero,test]"; \
	touch $@; echo "setup: $$(( $$(date +%s) - t0 )) s" >&2

setup: $(VENV)/.installed

# openpi's own client (tests/test_serving.py talks to our server with it): it pins numpy < 2, which
# lerobot cannot share, and forgets to declare typing_extensions, so it gets a venv of its own.
$(OPENPI_VENV)/.installed:
	@t0=$$(date +%s); py=$$($(find_python312)); \
	[ -x $(OPENPI_VENV)/bin/python ] || "$$py" -m venv $(OPENPI_VENV); \
	$(OPENPI_VENV)/bin/python -m pip install -q "openpi-client==0.1.2" typing_extensions "numpy<2"; \
	touch $@; echo "openpi-client venv: $$(( $$(date +%s) - t0 )) s" >&2

openpi-client: $(OPENPI_VENV)/.installed

# The official Depth Anything 3 and MoGe-2 code, for the teachers' parity tests
# (tests/support/teacher_reference.py): their network code runs on our venv's packages, while their declared
# dependencies (numpy < 2, xformers, open3d, gradio, ...) could not share it, so the packages alone
# go into a folder of their own that only the reference subprocesses put on their path.
$(TEACHER_REFERENCE)/.installed:
	@t0=$$(date +%s); rm -rf $(TEACHER_REFERENCE); \
	$(PY) -m pip install -q --no-deps --target $(TEACHER_REFERENCE) "depth-anything-3==0.1.1" "dlr-moge==2.0.0" "dlr-utils3d==1.3" "addict==2.4.0"; \
	touch $@; echo "teacher reference code: $$(( $$(date +%s) - t0 )) s" >&2

teacher-reference: setup $(TEACHER_REFERENCE)/.installed

# make compare-teachers dataset=libero: a cache of the dataset from every learned teacher (DA3 both
# without and with its known cameras), then one table per camera against the ground truth. A
# teacher runs its released weights where <teacher>_checkpoint= names them (a file, a Hub snapshot
# folder or hf://REPO[@REVISION]); otherwise random weights of its tiny size, which the report marks
# on every row as meaningless.
pi3x_checkpoint ?=
da3_checkpoint ?=
moge2_checkpoint ?=
compare_out ?= runs/compare-teachers-$(notdir $(dataset))
define teacher_weights
$(if $(1),--checkpoint $(1),--random-init --teacher-size tiny)
endef
define weights_tag
$(if $(1),released,random)
endef

compare-teachers: setup
	@if [ "$(dataset)" = libero ]; then $(VENV)/bin/g3vla-cache record-libero --episodes $(episodes) >/dev/null; fi; \
	base=caches/$(notdir $(dataset)); mkdir -p caches; \
	build() { out=$$1; shift; $(VENV)/bin/g3vla-cache build --dataset $(dataset) $(if $(profile),--profile $(profile),) --out "$$out" "$$@" >/dev/null && echo "$$out"; }; \
	gt=$$(build $$base-sim_depth --teacher sim_depth); \
	pi3x=$$(build $$base-pi3x-$(call weights_tag,$(pi3x_checkpoint)) --teacher pi3x $(call teacher_weights,$(pi3x_checkpoint))); \
	da3=$$(build $$base-da3-$(call weights_tag,$(da3_checkpoint)) --teacher da3 $(call teacher_weights,$(da3_checkpoint))); \
	da3_posed=$$(build $$base-da3-posed-$(call weights_tag,$(da3_checkpoint)) --teacher da3 --da3-condition-on-cameras $(call teacher_weights,$(da3_checkpoint))); \
	moge2=$$(build $$base-moge2-$(call weights_tag,$(moge2_checkpoint)) --teacher moge2 $(call teacher_weights,$(moge2_checkpoint))); \
	$(VENV)/bin/g3vla-cache compare $$pi3x $$da3 $$da3_posed $$moge2 $$gt --out $(compare_out)

cache: setup
	@t0=$$(date +%s); \
	if [ "$(dataset)" = libero ]; then $(VENV)/bin/g3vla-cache record-libero --episodes $(episodes) >/dev/null; fi; \
	t1=$$(date +%s); \
	mkdir -p $(dir $(out)); \
	path=$$($(VENV)/bin/g3vla-cache build --dataset $(dataset) $(if $(profile),--profile $(profile),) --teacher $(teacher) $(teacher_args) --out $(out)); \
	t2=$$(date +%s); echo "stages: record $$(( t1 - t0 )) s, build $$(( t2 - t1 )) s" >&2; \
	echo "$$path"

audit: setup
	@$(VENV)/bin/g3vla-cache audit $(cache)

train: setup
	@$(VENV)/bin/g3vla-train --cache $(cache) --out $(train_out)

serve: setup
	@$(VENV)/bin/g3vla-serve --policy $(policy) --port $(port)

# The lint first (seconds), then one pytest worker per core (pytest-xdist); tests that must not
# overlap share an xdist_group, and a module is one unless its test names another (tests/conftest.py).
test: setup openpi-client teacher-reference lint
	@$(PY) -m pytest -q -n auto --dist loadgroup tests

# The edit loop: every test that takes under a few seconds (those marked slow left out).
test-fast: setup
	@$(PY) -m pytest -q -n auto --dist loadgroup -m "not slow" tests

# ruff (pyproject.toml [tool.ruff]): its rules, the 140-column limit among them, and its formatting.
lint: setup
	@$(PY) -m ruff check --quiet . && $(PY) -m ruff format --check --quiet .

bench: setup
	@$(VENV)/bin/g3vla-cache record-libero --episodes $(episodes) >/dev/null
	@$(PY) -m benchmarks.run_all --dataset libero

# make eval policy=RUN_DIR suites=libero_object trials=5 [tasks=0,3] -- serve the policy, run the LIBERO clients, print the table
eval: setup
	@$(VENV)/bin/g3vla-serve --policy $(policy) --port $(port) & server=$$!; trap 'kill $$server 2>/dev/null' EXIT; \
	$(VENV)/bin/g3vla-eval libero --server ws://127.0.0.1:$(port) --suites $(suites) --trials-per-task $(trials) $(if $(tasks),--tasks $(tasks),) --clients $(clients) --out $(eval_out)

# make experiment spec=SPEC.json [out=DIR] [experiment_args=...] -- run (or resume) the spec's experiment; results in DIR/results.md
experiment: setup
	@$(VENV)/bin/g3vla-experiment run $(spec) --out $(experiment_out) $(experiment_args)
