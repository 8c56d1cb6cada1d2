# fusemap: `make demo` runs the demo, `make test` runs the tests; both set everything up first
# (Debian system libraries, a virtual environment in .venv, the package and its dev tools).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
# shared libraries the wheels need: open3d (libusb, libgomp), its offscreen renderer (vulkan)
SYSTEM_LIBS := libusb-1.0-0 libgomp1 libvulkan1 mesa-vulkan-drivers
# the tests open report.html in headless Chromium
TEST_SYSTEM_PACKAGES := chromium

.PHONY: setup test-setup demo test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@if command -v apt-get >/dev/null && { ! ldconfig -p | grep -q 'libusb-1.0.so.0' || \
		! ldconfig -p | grep -q 'libvulkan.so.1' || ! ls /usr/share/vulkan/icd.d/lvp_icd*.json \
		>/dev/null 2>&1; }; then \
		echo "installing system libraries: $(SYSTEM_LIBS)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq $(SYSTEM_LIBS) >/dev/null; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@touch $@

test-setup:
	@if command -v apt-get >/dev/null && ! command -v chromium >/dev/null; then \
		echo "installing for the tests: $(TEST_SYSTEM_PACKAGES)"; \
		$(SUDO) apt-get update -qq && $(SUDO) env DEBIAN_FRONTEND=noninteractive \
		apt-get install -y -qq $(TEST_SYSTEM_PACKAGES) >/dev/null; \
	fi

demo: setup
	$(BIN)/fusemap run sample_projects/walk --out out/demo

test: setup test-setup
	$(BIN)/python -m pytest -q -n 2

bench: setup
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python benchmarks/bench_engine.py
	$(BIN)/python benchmarks/bench_reduce.py
	$(BIN)/python -m benchmarks.bench_fusion --png out/bench

clean:
	rm -rf $(VENV) out
