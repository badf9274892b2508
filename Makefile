# Two commands do everything on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
DEMO_ROOT ?= data/demo-random
DEMO_EPISODES ?= 20

.PHONY: demo test install system-deps bench clean

# A Python 3.12 interpreter (lerobot 0.6 needs >= 3.12): pyenv's, else one on PATH.
PYTHON312 := $(shell for p in $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12 python3.12; do \
	"$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo "$$p"; break; }; done)

install: $(STAMP)

# EGL (Mesa) renders MuJoCo offscreen without a display; FFmpeg's shared libraries let torchcodec (LeRobot's
# default video decoder) load; Chromium (driven by Playwright) opens the served viewer in a test. Install them
# where the image lacks them (Debian bookworm ships FFmpeg 5.1).
FFMPEG_LIBS := libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL.so.1'; then \
		echo "installing Mesa EGL for offscreen rendering"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1-mesa-dri libegl-mesa0; \
	fi
	@if ! ldconfig -p | grep -q 'libavformat.so'; then \
		echo "installing FFmpeg's libraries for torchcodec"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(FFMPEG_LIBS); \
	fi
	@if ! test -x /usr/bin/chromium; then \
		echo "installing Chromium for the web viewer's browser test"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	fi

$(STAMP): requirements.lock pyproject.toml plugins/lerobot_env_gvf/pyproject.toml plugins/lerobot_policy_gvf/pyproject.toml | system-deps
	@test -n "$(PYTHON312)" || { echo "no Python 3.12 found (lerobot 0.6 needs it); install one, e.g. with pyenv"; exit 1; }
	test -x $(BIN)/python || $(PYTHON312) -m venv $(VENV)
	$(BIN)/python -m pip install -q --no-cache-dir --upgrade pip
	$(BIN)/python -m pip install -q --no-cache-dir -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps -e .
	# LeRobot's scripts import installed lerobot_env_* distributions: this one registers `lerobot-eval --env.type=gvf`
	$(BIN)/python -m pip install -q --no-deps -e plugins/lerobot_env_gvf
	# ... and lerobot_policy_* ones: this one registers `lerobot-train --policy.type=gvf_imitation` (and gvf_proposal)
	$(BIN)/python -m pip install -q --no-deps -e plugins/lerobot_policy_gvf
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/gvf collect --source random --episodes $(DEMO_EPISODES) --root $(DEMO_ROOT) --seed 0
	@echo
	@echo "dataset: $(DEMO_ROOT) (card: $(DEMO_ROOT)/README.md)"
	@echo "view episode 0:  $(BIN)/gvf view --root $(DEMO_ROOT) --episode 0 --save $(DEMO_ROOT)/episode0.rrd && $(BIN)/rerun $(DEMO_ROOT)/episode0.rrd"
	@echo "   or in a browser: $(BIN)/gvf view --root $(DEMO_ROOT) --episode 0 --web"

# Two test processes, one per core (tests/conftest.py gives each one OpenMP thread); a file's tests stay together,
# so a module's fixture (the tiny pipeline run) is built once. 7.8 min for the 298 tests on a 2-core machine, alone
# (December 2026, from a fresh clone; the tiny pipeline fixture 1.9 min of it); the 15 slowest are listed at the end.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

# Every benchmark that needs no trained model, one after another, and one report (benchmarks/results/bench/report.md)
bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) data .pytest_cache
