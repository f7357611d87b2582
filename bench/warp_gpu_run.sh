#!/usr/bin/env bash
# One lent-GPU session of the Warp benchmark (docs/gpu.md), run from the repository root on the
# device machine after `mkdir -p ~/w && cp .wa/* ~/w/` (previous call) with .wb/ carried:
#   source .wb/unpack.sh, restore Warp's CPU compiler, build the C kernel, then tests, parity,
#   per-stage profile and the table. Writes everything under $OUT; prints the table last.
set -u
source .wb/unpack.sh
[ -f ~/w/warp-clang.so.xz ] && xz -dc ~/w/warp-clang.so.xz > ~/site/warp/bin/warp-clang.so
export PYTHONPATH=$PWD:$PYTHONPATH PYTHONUNBUFFERED=1
export COLLOC_SCENE_NPZ=$PWD/.wb/bench_scene.npz
out=${OUT:-/tmp/out}; mkdir -p "$out"
python3 colloc/tracker/_build.py > "$out/build.log" 2>&1 || echo "C BUILD FAILED (see build.log)"
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem,power.draw --format=csv
python3 -m pytest tests/tracker/test_warp.py -q -p no:cacheprovider > "$out/pytest.txt" 2>&1
tail -2 "$out/pytest.txt"
python3 bench/warp_parity.py --device cuda:0 --targets 4 --particles 4194304 --frames 3 \
    > "$out/parity.txt" 2>&1; tail -1 "$out/parity.txt"
python3 bench/warp_table.py --gpu-only --profile --classify-rows \
    --particles ${PROFILE_N:-1024 16384 65536 1048576 4194304 8000000} \
    --blocking ${BLOCKINGS:-} > "$out/profile.txt" 2> "$out/profile_err.txt"
grep stages "$out/profile_err.txt" | grep -v "x[0-9]" | sed 's/(eager, ms)//'
cat "$out/profile.txt"
if [ "${NCU:-1}" = 1 ]; then  # hardware counters of the two heavy kernels at 4 M particles
    ncu_bin=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
    timeout 150 "$ncu_bin" -k regex:"predict_weight|resample_reduce" -c 2 --launch-skip 6 \
        --section SpeedOfLight --section Occupancy --section LaunchStats \
        python3 bench/warp_table.py --gpu-only --particles 4194304 --min-time 0 \
        > "$out/ncu.txt" 2>&1
    grep -E "k_|Throughput|Achieved Occupancy|Registers Per|Theoretical Occ|Duration" "$out/ncu.txt"
fi
python3 bench/warp_table.py --no-c --gpu-only --targets 4 --particles 1048576 4194304 \
    > "$out/table_t4.txt" 2>&1
python3 bench/warp_table.py --particles ${TABLE_N:-1024 4096 16384 65536 262144 1048576 4194304 8000000} \
    > "$out/table.txt" 2> "$out/table_err.txt"
tail -4 "$out/table_t4.txt"
cat "$out/table.txt"
