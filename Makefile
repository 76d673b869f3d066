# Two entry points: `make demo` (set-up, then the main job on the default scene)
# and `make test` (set-up, then the whole suite). Both work as root on a fresh machine.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
SCENE ?= scenes/baghdad_sulcus.toml
OUT ?= runs/demo
# Debian packages: EGL + Mesa llvmpipe for off-screen GL, libusb for `import open3d`,
# chromium for the report screenshot test, iproute2 for the end-to-end test in two network namespaces.
APT_PACKAGES := libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgles2 libusb-1.0-0 chromium iproute2

.PHONY: demo test setup apt venv js bench clean

setup: apt venv js

apt:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

# Node.js for the JavaScript flight software in examples/js_lander (its CI test flies a landing).
JS_EXAMPLE := examples/js_lander
js: $(JS_EXAMPLE)/node_modules/.stamp-installed

$(JS_EXAMPLE)/node_modules/.stamp-installed: $(JS_EXAMPLE)/package-lock.json
	@if ! command -v node >/dev/null || ! command -v npm >/dev/null; then \
	  echo "installing Debian packages: nodejs npm"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends nodejs npm; \
	fi
	npm ci --prefix $(JS_EXAMPLE) --no-audit --no-fund --silent
	touch $@

venv: $(VENV)/.stamp-installed

$(VENV)/.stamp-installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

demo: setup
	$(VENV)/bin/tigerstripe land $(SCENE) --out $(OUT)/landing

test: setup
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest -q tests

bench: setup
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache $(JS_EXAMPLE)/node_modules
