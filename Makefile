# colloc: the two commands a new user needs are `make demo` and `make test`.
PY ?= python3
VENV ?= .venv
VPY := $(VENV)/bin/python
MAVPROXY_VENV ?= .venv-mavproxy

.PHONY: setup setup-run demo test test-fast lint ctest ctest-asan ctest-aarch64 mavlink-c bench mavproxy-venv \
	emulate-xl430 test-hardware native bench-tracker bench-warp eval-mrclam clean

# --no-compile: Python compiles only what is imported, on first import; compiling every installed
# module up front is half of a fresh setup's time
PIP_INSTALL = -m pip install -q --no-compile

$(VPY):
	$(PY) -m venv $(VENV)
	$(VPY) $(PIP_INSTALL) --upgrade pip

# the test tools plus the optional ROS 2 and live-view extras, so their tests run (not skip);
# `make test EXTRAS=test` leaves those two out
EXTRAS ?= test,ros2,view
setup: $(VPY)
	$(VPY) $(PIP_INSTALL) -e '.[$(EXTRAS)]'

# the demo needs only the package itself (no test tools, no Warp)
setup-run: $(VPY)
	$(VPY) $(PIP_INSTALL) -e .

demo: setup-run
	$(VENV)/bin/colloc demo

# A venv of its own: MAVProxy pulls opencv-python, which clobbers the headless build.
mavproxy-venv: $(MAVPROXY_VENV)/bin/mavproxy.py
$(MAVPROXY_VENV)/bin/mavproxy.py:
	$(PY) -m venv $(MAVPROXY_VENV)
	$(MAVPROXY_VENV)/bin/python $(PIP_INSTALL) MAVProxy

test: setup mavproxy-venv
	$(VPY) -m ruff check colloc tests bench
	COLLOC_MAVPROXY=$(abspath $(MAVPROXY_VENV))/bin/mavproxy.py $(VPY) -m pytest -q

test-fast: setup
	$(VPY) -m pytest -q -x -m "not slow"

lint: setup
	$(VPY) -m ruff check colloc tests bench

ctest:
	$(MAKE) -C native test

ctest-asan:
	$(MAKE) -C native asan

ctest-aarch64:
	$(MAKE) -C native aarch64

# host, ASan/UBSan and aarch64-under-qemu builds of the C kernel's tests
native:
	$(MAKE) -C native test asan aarch64

# Fusion on real robot-to-robot data (UTIAS MRCLAM Dataset 6, beside the checkout in ../shared)
MRCLAM ?= ../shared/data/mrclam/MRCLAM_Dataset6
eval-mrclam: setup
	$(VENV)/bin/colloc eval mrclam $(MRCLAM) --json --plots out/mrclam

bench-tracker: setup
	$(VENV)/bin/colloc bench tracker

# C vs Warp-cpu vs Warp-cuda (docs/gpu.md); on a GPU machine: make bench-warp WARP_ARGS=--device=cuda:0
bench-warp: setup
	$(VPY) bench/warp_table.py $(WARP_ARGS)

mavlink-c: setup
	$(VPY) -m colloc.mavlink.dialect --c-out build/mavlink-c

# Single-threaded BLAS: the figures are per core, and threads only add noise on a shared box.
bench: setup
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(VPY) -m pytest bench --benchmark-only -q

# A virtual XL430 on a pty (prints its path): drive it with colloc or DynamixelSDK.
emulate-xl430: setup
	$(VENV)/bin/colloc emulate xl430 --ids 1,2

# Real devices attached: COLLOC_DXL_PORT, COLLOC_I2C_BUS, COLLOC_CAMERA (README, Hardware tests).
test-hardware: setup
	COLLOC_HARDWARE=1 $(VPY) -m pytest -v -m hardware tests

clean:
	rm -rf build native/tests/build .pytest_cache .benchmarks colloc/tracker/_colloc_pf*.so
