"""The C tests through make: host build, ASan/UBSan, and aarch64 under qemu-user."""

import shutil
import subprocess
from pathlib import Path

import pytest

NATIVE = Path(__file__).resolve().parents[2] / "native"


def make(target, build_dir):
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.skip("make or a C compiler is missing")
    proc = subprocess.run(["make", "-s", "-C", str(NATIVE), f"BUILD={build_dir}", target],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "all passed" in proc.stdout
    return proc.stdout


def test_make_test(tmp_path):
    make("test", tmp_path)


def test_make_asan(tmp_path):
    make("asan", tmp_path)


def test_make_aarch64(tmp_path):
    if shutil.which("aarch64-linux-gnu-gcc") is None or shutil.which("qemu-aarch64") is None:
        pytest.skip("aarch64-linux-gnu-gcc or qemu-aarch64 not installed")
    out = make("aarch64", tmp_path)
    assert "none available" in out  # no AVX on aarch64: the portable path ran


def test_make_ab_compares_two_kernels(tmp_path):
    # the A/B timing tool: this tree against a copy of itself, and against a copy whose RNG
    # differs (its states must be told apart)
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.skip("make or a C compiler is missing")
    same, other = tmp_path / "same", tmp_path / "other"
    for d in (same, other):
        shutil.copytree(NATIVE, d, ignore=shutil.ignore_patterns("build", "tests"))
    rng_h = other / "colloc_rng.h"
    rng_h.write_text(rng_h.read_text().replace("0x7feb352dU", "0x7feb352fU"))

    def ab(base):
        proc = subprocess.run(["make", "-s", "-C", str(NATIVE), f"BUILD={tmp_path / 'b'}", "ab",
                               f"BASE={base}", "N=1024", "FRAMES=40"],
                              capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        rows = [line for line in proc.stdout.splitlines() if "median" in line]
        assert len(rows) == 4 and all(float(r.split("median")[1].split()[0]) > 0 for r in rows)
        return proc.stdout

    assert "DIFFERS" not in ab(same)
    assert ab(other).count("STATE DIFFERS") == 2  # both copies of this tree's build
