# C kernel tests: host build, ASan/UBSan, and an aarch64 (Jetson) cross build run under qemu-user.
CC ?= cc
CROSS_CC ?= aarch64-linux-gnu-gcc
QEMU ?= qemu-aarch64
BUILD ?= build
# same floating-point flags as the CFFI build (colloc/tracker/_build.py): parity needs them
FPFLAGS = -ffp-contract=off -fno-math-errno -fno-trapping-math
CFLAGS = -std=c11 -O2 -Wall -Wextra -Wpedantic -Werror $(FPFLAGS)
SRC = colloc_classmap.c colloc_pf.c colloc_predict.c colloc_resample.c colloc_search.c \
      colloc_weigh.c
HDR = colloc_classmap.h colloc_pf.h colloc_pixel.h colloc_predict.h colloc_resample.h colloc_rng.h \
      colloc_search.h colloc_simd.h colloc_weigh.h
TEST = tests/test_colloc_pf.c

.PHONY: all test asan aarch64 bench ab clean
all: test

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/test_host: $(SRC) $(HDR) $(TEST) | $(BUILD)
	$(CC) $(CFLAGS) -I. $(SRC) $(TEST) -lm -o $@

$(BUILD)/test_asan: $(SRC) $(HDR) $(TEST) | $(BUILD)
	$(CC) $(CFLAGS) -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined \
	    -fno-sanitize-recover=all -I. $(SRC) $(TEST) -lm -o $@

$(BUILD)/test_aarch64: $(SRC) $(HDR) $(TEST) | $(BUILD)
	$(CROSS_CC) $(CFLAGS) -static -I. $(SRC) $(TEST) -lm -o $@

$(BUILD)/bench: $(SRC) $(HDR) tests/bench_colloc_pf.c tests/harness.h | $(BUILD)
	$(CC) $(CFLAGS) -O3 -I. $(SRC) tests/bench_colloc_pf.c -lm -o $@

test: $(BUILD)/test_host
	$(BUILD)/test_host

asan: $(BUILD)/test_asan
	ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1 $(BUILD)/test_asan

aarch64: $(BUILD)/test_aarch64
	$(QEMU) $(BUILD)/test_aarch64

bench: $(BUILD)/bench
	$(BUILD)/bench

# A/B timing against another copy of the kernel sources, both built as the CFFI build is, in one
# process: make ab BASE=/path/to/other/native [N=4096] [FRAMES=3000] [LOST=1] [T=8] [SIMD=0]
# [SCENE=file from `colloc bench tracker --save-scene file`; default a synthetic frame]
N ?= 4096
FRAMES ?= 3000
SOFLAGS = -std=c11 -O3 $(FPFLAGS) -shared -fPIC -Wl,-Bsymbolic

$(BUILD)/ab: tests/ab_colloc_pf.c tests/harness.h colloc_pf.h | $(BUILD)
	$(CC) $(CFLAGS) -I. tests/ab_colloc_pf.c -ldl -o $@

$(BUILD)/libab_here.so: $(SRC) $(HDR) | $(BUILD)
	$(CC) $(SOFLAGS) -I. $(SRC) -lm -o $@

ab: $(BUILD)/ab $(BUILD)/libab_here.so
	@test -n "$(BASE)" || { echo "usage: make ab BASE=<a native/ directory to compare with>"; exit 2; }
	$(CC) $(SOFLAGS) -I$(BASE) $(wildcard $(BASE)/colloc_*.c) -lm -o $(BUILD)/libab_base.so
	$(BUILD)/ab $(N) $(FRAMES) $(BUILD)/libab_base.so $(BUILD)/libab_here.so \
	    $(BUILD)/libab_base.so $(BUILD)/libab_here.so

clean:
	rm -rf $(BUILD)
