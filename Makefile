# SyncViolinist-RT — one entry point for setting up, the demo, the tests.
#   make demo    set up from nothing and run the main job on the shipped defaults
#   make test    set up from nothing (system packages included, as root) and run the whole suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out
# The external data sets (YTVF and TNUA annotations, real audio): DATA when given, else ../shared/data
# beside the checkout when it is there, else data/sources (what `make fetch-data` writes).
ifdef DATA
  DATA_FROM := DATA=$(DATA)
else ifneq ($(wildcard ../shared/data/ytvf),)
  DATA := ../shared/data
  DATA_FROM := ../shared/data beside the checkout
else
  DATA := data/sources
  DATA_FROM := data/sources, from make fetch-data
endif
APT_PACKAGES := fluidsynth libfluidsynth3 fluid-soundfont-gm timgm6mb-soundfont \
	musescore-general-soundfont-small libsndfile1 ffmpeg libportaudio2 jackd2 liblo-tools puredata-core \
	chromium blender

.PHONY: setup system-deps demo test lint clean data held-out-data model remeasure fetch-data data-source

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[train,dev]'
	touch $@

setup: $(VENV)/.installed

# Debian packages the integration tests use (FluidSynth, soundfonts, ffmpeg, PortAudio, JACK, liblo, Pd).
system-deps:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing:" $$missing; apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	  else echo "missing Debian packages (run as root, or: sudo apt-get install $$missing)"; exit 1; fi; \
	fi

DEMO_AUDIO := realtime/demo/demo.ogg
DEMO_PORT ?= 9000
# The main job on the shipped defaults: replay the demo through the shipped model, stream OSC to a
# local port where a receiver records what arrives, then draw a preview of exactly that.
demo: setup
	@mkdir -p $(OUT)/demo
	@$(VENV)/bin/syncviolin listen --port $(DEMO_PORT) --out $(OUT)/demo/streamed.npz --audio $(DEMO_AUDIO) \
	  --idle 3 --wait 120 & listener=$$!; sleep 1; \
	$(VENV)/bin/syncviolin replay $(DEMO_AUDIO) --osc 127.0.0.1:$(DEMO_PORT) \
	  --json-stats $(OUT)/demo/stats.json || { kill $$listener; exit 1; }; \
	wait $$listener
	$(PY) -m offline_train.preview $(OUT)/demo/streamed.npz --out $(OUT)/demo/preview.png
	$(PY) -m offline_train.preview $(OUT)/demo/streamed.npz --out $(OUT)/demo/preview.gif --duration 10
	@echo "demo: streamed to OSC 127.0.0.1:$(DEMO_PORT); received frames in $(OUT)/demo/streamed.npz,"
	@echo "      engine stats in $(OUT)/demo/stats.json, preview in $(OUT)/demo/preview.png and preview.gif."
	@echo "      Unity: realtime/receivers/unity/SyncViolinistReceiver.cs with --coords unity;"
	@echo "      TouchDesigner: realtime/receivers/touchdesigner.md (OSC In CHOP/DAT on port $(DEMO_PORT))."

# The public data sets from their authors' repositories, pinned and verified, into data/sources.
fetch-data: setup
	$(PY) -m offline_train.fetch --out data/sources

data-source:
	@echo "data: $(abspath $(DATA)) ($(DATA_FROM))"

# The default model from nothing: every run, the evaluation, the export; shipped to models/pretrained.
model: setup data-source
	@[ -d data/full/train ] || $(MAKE) data
	@[ -f data/held_out_timbre/summary.json ] || $(MAKE) held-out-data
	$(PY) -m offline_train.pipeline --data data/full --runs runs/default --ship models/pretrained --real $(DATA)/real \
		--held-out-timbre data/held_out_timbre

# The shipped model measured again (real audio, held-out timbre) with the engine's decoder and tracker as
# they are now; trains nothing.
remeasure: setup data-source
	@[ -f data/held_out_timbre/summary.json ] || $(MAKE) held-out-data
	$(PY) -m offline_train.pipeline --remeasure --ship models/pretrained --real $(DATA)/real \
		--held-out-timbre data/held_out_timbre

# The full training set: every YTVF and TNUA piece and 200 music21 tunes; FluidSynth, built-in and real
# sampled violin sounds, through real rooms; a share of the sampler takes fingered sul G, D or A.
data: system-deps setup data-source
	@[ -d $(DATA)/ytvf ] && [ -d $(DATA)/tnua ] || { echo "data: no YTVF/TNUA annotations at $(DATA):\
	 run make fetch-data, or pass DATA=/path/to/data"; exit 1; }
	$(PY) -m offline_train.dataset.build --ytvf $(DATA)/ytvf --tnua $(DATA)/tnua --music21 200 \
		--real $(DATA)/real --out data/full --renderer mixed --seed 0

# The held-out-timbre test set: the test split's pieces played by the sampler from the held-out real
# notes only, in the held-out real rooms only (the shipped model is measured on it).
held-out-data: system-deps setup data-source
	$(PY) -m offline_train.dataset.build --ytvf $(DATA)/ytvf --tnua $(DATA)/tnua --music21 200 \
		--real $(DATA)/real --out data/held_out_timbre --seed 0 --held-out-timbre

test: system-deps setup data-source
	SYNCVIOLIN_DATA=$(abspath $(DATA)) SYNCVIOLIN_DATA_FROM="$(DATA_FROM)" $(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache .mypy_cache
