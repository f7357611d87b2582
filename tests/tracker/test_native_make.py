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
