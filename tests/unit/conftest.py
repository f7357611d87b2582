import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

SCENE = '''
name = "unit-test"
duration_s = 60.0
[area]
x_m = [-2.0, 8.0]
y_m = [-4.0, 4.0]
[camera]
width_px = 320
height_px = 240
hfov_deg = 62.2
[lidar]
samples = 3
[[unit]]
id = 1
top = "green"
bottom = "red"
trajectory = { kind = "static", pose = [0.0, 0.0, 0.0] }
[[unit]]
id = 2
top = "blue"
bottom = "yellow"
trajectory = { kind = "static", pose = [3.0, 1.0, 0.5] }
[[unit]]
id = 3
top = "magenta"
bottom = "green"
trajectory = { kind = "static", pose = [-1.0, 2.5, 0.5] }
'''


@pytest.fixture
def scene(tmp_path):
    """Write the small three-unit scenario, with extra TOML (faults) appended."""
    def make(extra: str = "") -> Path:
        path = tmp_path / "scene.toml"
        path.write_text(SCENE + extra)
        return path
    return make
