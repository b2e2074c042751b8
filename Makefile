# matmap: two commands do all set-up on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP_RUNTIME := $(VENV)/.stamp-runtime
STAMP_DEV := $(VENV)/.stamp-dev
# numba's compiled mapper kernels (in-tree cache of the editable install), rebuilt when they change
STAMP_KERNELS := $(VENV)/.stamp-kernels
# checkov pins old packaging/networkx that break pytest and scikit-image: it gets its own venv.
TOOLS_VENV := .venv-tools
STAMP_TOOLS := $(TOOLS_VENV)/.stamp-tools
# torch is pinned to the CPU build on local disk; an unpinned torch would pull a CUDA build.
TORCH_PIN := torch==2.13.0
# The runtime image's pinned dependency set; every venv installs under it, so tests run
# exactly what the image runs (and a new upstream release cannot change CI).
LOCK := deploy/requirements-runtime.txt

.PHONY: demo test bench protos lock sysdeps sysdeps-test clean

# open3d needs the system library libusb-1.0-0.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  if [ "$$(id -u)" = 0 ]; then (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0; fi; \
	fi

# Test-only system tools: the C++ client example (tests/cpp), the HAProxy fleet (tests/fleet) and
# promtool (package prometheus: tests/deploy/test_monitoring.py checks deploy/monitoring with it) and
# chromium (tests/devkit/test_live_view_screenshot.py: rerun's web viewer, headless).
# Without them those tests skip with the reason, so a failed install does not stop `make test`.
TEST_DEBS := cmake g++ pkg-config libgrpc++-dev protobuf-compiler-grpc haproxy prometheus chromium
sysdeps-test:
	@missing=$$(for p in $(TEST_DEBS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then echo "installing" $$missing "(test tools)"; \
	  if [ "$$(id -u)" = 0 ]; then (apt-get update -qq && apt-get install -y -qq $$missing) >/dev/null; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq $$missing; fi \
	  || echo "could not install the test tools: tests/cpp and tests/fleet will skip"; fi

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# The client distribution (client/: matmap, matmap.v1, matmap.client) goes in first: the
# server's pyproject depends on matmap-client, which no index has.
$(STAMP_RUNTIME): pyproject.toml client/pyproject.toml $(LOCK) | $(BIN)/python sysdeps
	$(BIN)/pip install -q -c $(LOCK) -e ./client
	$(BIN)/pip install -q -c $(LOCK) -e '.[devkit]'
	touch $@

$(STAMP_DEV): pyproject.toml client/pyproject.toml $(LOCK) | $(BIN)/python sysdeps
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -c $(LOCK) -e ./client
	$(BIN)/pip install -q -c $(LOCK) -e '.[devkit,train,dev]'
	touch $@

$(STAMP_TOOLS): deploy/requirements-tools.txt
	$(PY) -m venv $(TOOLS_VENV)
	$(TOOLS_VENV)/bin/pip install -q -r deploy/requirements-tools.txt
	touch $@

# Compile the mapper kernels once into numba's cache (~40 s), so no later command pays it silently;
# the image does the same in its build (mapper/build_kernel_cache.py).
$(STAMP_KERNELS): mapper/kernels.py | $(BIN)/python
	@echo "compiling the mapper kernels into numba's cache (once, ~40 s)"
	$(BIN)/python -c "from matmap.mapper.voxel_map import warm_up_kernels; print(f'mapper kernels ready in {warm_up_kernels():.1f} s')"
	touch $@

demo: sysdeps $(STAMP_RUNTIME) $(STAMP_KERNELS)
	$(BIN)/matmap demo --out out/demo

test: sysdeps sysdeps-test $(STAMP_DEV) $(STAMP_TOOLS)
	$(BIN)/python -m pytest -q

bench: sysdeps $(STAMP_DEV) $(STAMP_KERNELS)
	mkdir -p out/bench
	$(BIN)/matmap bench all --json --out out/bench

# Regenerate the Python stubs from protos/ (tests/test_protos.py fails if they drift).
protos: $(STAMP_DEV)
	$(BIN)/python -m matmap.devkit.protogen

# Re-pin the runtime image's dependency set from .venv (tests fail when the lock is stale).
lock: $(STAMP_DEV)
	$(BIN)/python deploy/lock_runtime.py

clean:
	rm -rf out .pytest_cache
