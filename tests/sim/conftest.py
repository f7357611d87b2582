from pathlib import Path

import pytest

from colloc.sim.scenario import parse


@pytest.fixture
def make_scenario():
    """A factory: a scenario from unit dicts, camera noise, blur and lighting swing off."""

    def make(units, area=None, camera=None, **top):
        cam = {"noise_sigma": 0.0, "lighting_amplitude": 0.0, "blur_sigma_px": 0.0,
               **(camera or {})}
        data = {"name": "t", "area": area or {"x_m": [-1.0, 20.0], "y_m": [-5.0, 5.0]},
                "camera": cam, "unit": units, **top}
        return parse(data, Path("<test>"))

    return make
