# ParticleFormer: set-up, tests and the demo on a fresh Debian machine (run as root).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
DEBIAN_PACKAGES := libusb-1.0-0 libgomp1 libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1
# what only the tests need: a real browser for the planner's live 3D page (tests/launcher/test_live_view.py)
TEST_DEBIAN_PACKAGES := chromium
TORCH := torch==2.13.0
PYTEST_ARGS ?=

.PHONY: setup system-deps test-deps test test-e2e demo compose-smoke results clean

$(VENV)/.done: pyproject.toml
	$(MAKE) system-deps
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip
	# CPU torch first, pinned: an unpinned torch would resolve a multi-GB CUDA build.
	$(PIP) install $(TORCH)
	$(PIP) install -e '.[dev]'
	touch $@

setup: $(VENV)/.done

system-deps:
	@if command -v apt-get >/dev/null 2>&1; then \
	  missing=""; for p in $(DEBIAN_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  fi; \
	fi

test-deps:
	@if command -v apt-get >/dev/null 2>&1; then \
	  missing=""; for p in $(TEST_DEBIAN_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then \
	    echo "installing Debian packages for the tests:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  fi; \
	fi

# pytest exits 5 when it collects no test; that is not a failure of the suite.
test: $(VENV)/.done test-deps
	MUJOCO_GL=egl $(PY) -m pytest $(PYTEST_ARGS); rc=$$?; if [ $$rc -eq 5 ]; then rc=0; fi; exit $$rc

# the end-to-end closed-loop runs of `pf demo` (real processes; a few minutes)
test-e2e: $(VENV)/.done
	MUJOCO_GL=egl $(PY) -m pytest -m e2e tests/launcher/test_end_to_end.py $(PYTEST_ARGS)

demo: $(VENV)/.done
	MUJOCO_GL=egl $(VENV)/bin/pf demo

# the Compose deployment built, started, checked from the host and stopped (deploy/compose-smoke.sh;
# as root on a bare Debian host it installs Docker's engine and Compose v2 first; ~10 min)
compose-smoke: $(VENV)/.done
	deploy/compose-smoke.sh

clean:
	rm -rf $(VENV) build *.egg-info
