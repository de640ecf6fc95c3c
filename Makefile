# SyncViolinist-RT — one entry point for setting up, the demo, the tests.
#   make demo    set up from nothing and run the main job on the shipped defaults
#   make test    set up from nothing (system packages included, as root) and run the whole suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DATA ?= ../shared/data
OUT ?= out
APT_PACKAGES := fluidsynth libfluidsynth3 fluid-soundfont-gm timgm6mb-soundfont \
	musescore-general-soundfont-small libsndfile1 ffmpeg libportaudio2 jackd2 liblo-tools puredata-core

.PHONY: setup system-deps demo test lint clean data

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

demo: setup
	@[ -d "$(DATA)/ytvf" ] || { echo "demo: expected the YTVF annotations at $(DATA)/ytvf" \
	  "(../shared/data beside the checkout; elsewhere: make demo DATA=/path/to/data)"; exit 2; }
	$(PY) -m offline_train.build_dataset --ytvf $(DATA)/ytvf --out $(OUT)/demo-data --pieces 3 --renderer builtin
	$(PY) -m offline_train.preview "$$(ls $(OUT)/demo-data/train/*.npz | head -n 1)" --out $(OUT)/demo-preview.png
	$(PY) -m offline_train.preview "$$(ls $(OUT)/demo-data/train/*.npz | head -n 1)" --out $(OUT)/demo-preview.gif
	@echo "demo: dataset in $(OUT)/demo-data/, preview in $(OUT)/demo-preview.png and $(OUT)/demo-preview.gif"

# The full training set: every YTVF and TNUA piece and 200 music21 tunes, FluidSynth and built-in sounds.
data: system-deps setup
	$(PY) -m offline_train.build_dataset --ytvf $(DATA)/ytvf --tnua $(DATA)/tnua --music21 200 \
		--out data/full --renderer mixed --seed 0

test: system-deps setup
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache .mypy_cache
