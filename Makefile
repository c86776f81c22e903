# aopredict: one place for every install, build and test step.
#   make demo   run the main job (installs what is missing)
#   make test   run every test: ctest (Release, then ASan+UBSan, then the shared-memory
#               suites under TSan) and pytest
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
APT_PKGS := g++ make libeigen3-dev libgtest-dev
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
JOBS ?= $(shell nproc)
SOURCES := $(shell find cpp bindings python -type f \( -name '*.cpp' -o -name '*.hpp' -o -name '*.py' -o -name 'CMakeLists.txt' \)) CMakeLists.txt pyproject.toml
CMAKE := $(VENV)/bin/cmake
CTEST := $(VENV)/bin/ctest

.PHONY: all sysdeps venv install ctest ctest-sanitize ctest-tsan pytest test demo bench clean

all: install

# Debian packages (Eigen 3.4, GoogleTest); apt-get only when one is missing.
build/.sysdeps:
	@missing=$$(for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  $(SUDO) apt-get update && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y $$missing; \
	fi
	@mkdir -p build && touch $@

# Virtual environment with the build tools.
$(VENV)/.tools: build/.sysdeps
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q "scikit-build-core>=0.10" "pybind11>=2.12" cmake ninja
	@touch $@

# The package itself (rebuilt when a source changes), with its test dependencies.
$(VENV)/.installed: $(VENV)/.tools $(SOURCES)
	$(VPY) -m pip install -q --no-build-isolation ".[test]"
	@touch $@

sysdeps: build/.sysdeps
venv: $(VENV)/.tools
install: $(VENV)/.installed

ctest: $(VENV)/.tools
	$(CMAKE) -S . -B build/ctest -G Ninja -DAOPREDICT_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=Release
	$(CMAKE) --build build/ctest -j $(JOBS)
	$(CTEST) --test-dir build/ctest --output-on-failure

# handle_sigbus=0: the sanitizer installs no SIGBUS handler of its own, so a
# SIGBUS outside the shm guard's mappings takes the default action (what
# test_shm_hostile's UnguardedSigbusStillKills checks); inside them, the
# guard's handler runs either way.
ASAN_OPTS := detect_leaks=1:abort_on_error=1:handle_sigbus=0
TSAN_OPTS := halt_on_error=1:handle_sigbus=0
ctest-sanitize: $(VENV)/.tools
	$(CMAKE) -S . -B build/ctest-asan -G Ninja -DAOPREDICT_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=RelWithDebInfo \
	  -DAOPREDICT_SANITIZE=address,undefined
	$(CMAKE) --build build/ctest-asan -j $(JOBS)
	ASAN_OPTIONS=$(ASAN_OPTS) UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
	  $(CTEST) --test-dir build/ctest-asan --output-on-failure

# The shared-memory suites (label "shm": streams, filter channel, hostile
# processes) under ThreadSanitizer; only their executables are built.
SHM_TESTS := test_shm_stream test_filter_channel test_shm_hostile
ctest-tsan: $(VENV)/.tools
	$(CMAKE) -S . -B build/ctest-tsan -G Ninja -DAOPREDICT_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=RelWithDebInfo \
	  -DAOPREDICT_SANITIZE=thread
	$(CMAKE) --build build/ctest-tsan -j $(JOBS) --target $(SHM_TESTS)
	TSAN_OPTIONS=$(TSAN_OPTS) $(CTEST) --test-dir build/ctest-tsan -L shm --output-on-failure

pytest: $(VENV)/.installed
	$(VPY) -m pytest -q -ra tests

test: ctest ctest-sanitize ctest-tsan pytest

demo: $(VENV)/.installed
	$(VENV)/bin/aopredict demo

bench: $(VENV)/.installed
	$(VPY) benchmarks/bench_core.py --out BENCHMARKS.md

clean:
	rm -rf build $(VENV)
