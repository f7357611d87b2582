"""The renderer: landmarks where the pinhole model puts them, occlusion, panning background."""

import cv2
import numpy as np
import pytest
from simhelpers import static

from colloc.base.errors import ConfigError
from colloc.sim.render import COLOUR_HSV, Renderer, colour_bgr
from colloc.sim.world import World


def _renderer(sc, seed=0):
    return Renderer(sc.camera, sc.landmark, {u.id: (u.top, u.bottom) for u in sc.units}, seed=seed)


def _mask(img, name, r=None, yaw=0.0):
    """Pixels of colour ``name``; with a renderer, only those drawn over its background."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(int)
    h = COLOUR_HSV[name][0]
    dh = np.abs(((hsv[..., 0] - h) + 90) % 180 - 90)
    m = (dh <= 3) & (hsv[..., 1] > 150) & (hsv[..., 2] > 60)
    if r is not None:
        m &= np.any(img != r._background(yaw), axis=2)
    return m


def test_landmark_appears_where_the_pinhole_model_says(make_scenario):
    sc = make_scenario([static(1, 0, 0), static(2, 4.0, 0.7, top="magenta", bottom="blue")])
    w, r = World(sc), _renderer(sc)
    img = r.render(w, 1, 0.1, t_s=0.0)
    lm = sc.landmark
    for name, z in (("magenta", lm.base_m + 0.75 * lm.height_m),
                    ("blue", lm.base_m + 0.25 * lm.height_m)):
        ys, xs = np.nonzero(_mask(img, name, r, 0.1))
        u, v = r.project((0.0, 0.0), 0.1, (4.0, 0.7, z))
        assert xs.size > 50
        assert xs.mean() == pytest.approx(u, abs=1.0)
        assert ys.mean() == pytest.approx(v, abs=1.5)
    # width of the silhouette: 2 R f / d pixels
    ys, xs = np.nonzero(_mask(img, "magenta", r, 0.1))
    d = np.hypot(4.0, 0.7)
    assert xs.max() - xs.min() + 1 == pytest.approx(2 * lm.radius_m * r.k.fx_px / d, abs=2)


def test_nearer_unit_occludes_the_farther_one(make_scenario):
    sc = make_scenario([static(1, 0, 0), static(2, 6.0, 0.0, top="magenta", bottom="blue"),
                        static(3, 3.0, 0.0, top="yellow", bottom="cyan")])
    r = _renderer(sc)
    img = r.render(World(sc), 1, 0.0, t_s=0.0)
    assert _mask(img, "yellow", r).sum() > 50
    assert _mask(img, "magenta", r).sum() == 0  # fully behind unit 3 (landmark and body)
    sc2 = make_scenario([static(1, 0, 0), static(2, 6.0, 0.0, top="magenta", bottom="blue"),
                         static(3, 3.0, 0.5, top="yellow", bottom="cyan")])
    r2 = _renderer(sc2)
    assert _mask(r2.render(World(sc2), 1, 0.0, t_s=0.0), "magenta", r2).sum() > 20


def test_behind_the_camera_is_not_drawn(make_scenario):
    sc = make_scenario([static(1, 0, 0), static(2, -3.0, 0.0, top="magenta", bottom="blue")])
    r = _renderer(sc)
    img = r.render(World(sc), 1, 0.0, t_s=0.0)
    assert not np.any(img != r._background(0.0))


def test_background_pans_with_the_bearing(make_scenario):
    sc = make_scenario([static(1, 0, 0)])
    r, w = _renderer(sc), World(sc)
    a = r.render(w, 1, 0.0, t_s=0.0).astype(int)
    shift = 40
    b = r.render(w, 1, shift / r.k.fx_px, t_s=0.0).astype(int)  # turn left: scene moves right
    assert np.abs(a[:, :-shift] - b[:, shift:]).mean() < 1.0
    assert np.abs(a - b).mean() > 5.0


def test_lighting_and_noise_change_the_frame(make_scenario):
    sc = make_scenario([static(1, 0, 0)], camera={"noise_sigma": 4.0,
                                                  "lighting_amplitude": 0.3})
    r, w = _renderer(sc), World(sc)
    gains = [r.lighting(t)[0] for t in np.linspace(0, sc.camera.lighting_period_s, 50)]
    assert max(gains) - min(gains) == pytest.approx(0.6, abs=0.02)
    rng = np.random.default_rng(0)
    a = r.render(w, 1, 0.0, t_s=0.0, rng=rng).astype(float)
    b = r.render(w, 1, 0.0, t_s=0.0, rng=rng).astype(float)
    assert 1.0 < np.abs(a - b).mean() < 10.0


def test_colours_sit_inside_the_trackers_ranges():
    colours = pytest.importorskip("colloc.tracker.colours")
    for name in COLOUR_HSV:
        hsv = cv2.cvtColor(colour_bgr(name).astype(np.uint8)[None, None], cv2.COLOR_BGR2HSV)
        dark = cv2.cvtColor((0.6 * 0.85 * colour_bgr(name)).astype(np.uint8)[None, None],
                            cv2.COLOR_BGR2HSV)  # darkest shade at the lowest lighting
        assert colours.NAMED[name].contains(hsv)[0, 0], name
        assert colours.NAMED[name].contains(dark)[0, 0], name


def test_unknown_colour_is_a_config_error():
    with pytest.raises(ConfigError, match="chartreuse"):
        colour_bgr("chartreuse")
