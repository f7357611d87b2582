import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not beside the checkout")
    return SHARED


def pytest_collection_modifyitems(config, items):
    if os.environ.get("COLLOC_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="hardware test: set COLLOC_HARDWARE=1 with the device attached")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
