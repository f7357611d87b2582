"""Pinhole rendering of the units' landmarks over real photographs.

Each unit is a dark body (cylinder, ``body_radius_m``, from the ground to ``base_m``) under its
landmark: a cylinder of radius 0.053 m and height 0.2 m in two stacked colours. The background is
a 360-degree strip made of scikit-image's photographs that pans with the camera's world bearing.
Only the landmarks' bounding boxes are drawn (far to near, so nearer units occlude) over the
cached strip, then a time-varying brightness gain and pixel noise from a precomputed bank: a
640x480 frame costs a few milliseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from colloc.base.errors import ConfigError
from colloc.sim.scenario import CameraSpec, LandmarkSpec

# Named landmark colours as OpenCV HSV (H in 0-180): saturated and bright, each well inside
# the tracker's named range (colloc.tracker.colours.NAMED; a test checks it).
COLOUR_HSV = {
    "red": (0, 235, 210),
    "orange": (14, 235, 235),
    "yellow": (27, 220, 225),
    "green": (60, 220, 185),
    "cyan": (92, 220, 205),
    "blue": (114, 225, 205),
    "purple": (138, 200, 190),
    "magenta": (157, 210, 210),
}
BODY_BGR = (48, 46, 44)


def colour_bgr(name: str) -> np.ndarray:
    if name not in COLOUR_HSV:
        raise ConfigError(f"unknown landmark colour {name!r}; known: {sorted(COLOUR_HSV)}")
    hsv = np.array([[COLOUR_HSV[name]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


@dataclass(frozen=True)
class CameraIntrinsics:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_spec(cls, cam: CameraSpec) -> CameraIntrinsics:
        fx = (cam.width_px / 2.0) / math.tan(math.radians(cam.hfov_deg) / 2.0)
        return cls(cam.width_px, cam.height_px, fx, fx, cam.width_px / 2.0, cam.height_px / 2.0)

    def bearing_of_column(self, u_px):
        """Angle (rad, CCW positive = to the left) of image column ``u_px`` off the optical axis."""
        return np.arctan((self.cx_px - np.asarray(u_px, dtype=float)) / self.fx_px)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0, self.cx_px], [0, self.fy_px, self.cy_px], [0, 0, 1.0]])


@lru_cache(maxsize=8)
def _panorama(names: tuple[str, ...], height_px: int, width_px: int) -> np.ndarray:
    """A (height, width, 3) BGR strip of real photographs covering 360 degrees."""
    import skimage.data

    tiles = []
    for name in names:
        loader = getattr(skimage.data, name, None)
        if loader is None:
            raise ConfigError(f"camera.background: skimage.data has no image {name!r}")
        img = np.asarray(loader())
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = np.ascontiguousarray(img[:, :, :3][:, :, ::-1])  # RGB -> BGR
        w = max(1, round(img.shape[1] * height_px / img.shape[0]))
        tiles.append(cv2.resize(img, (w, height_px), interpolation=cv2.INTER_AREA))
    strip = np.concatenate(tiles, axis=1)
    while strip.shape[1] < width_px:
        strip = np.concatenate([strip, strip[:, ::-1]], axis=1)  # mirrored repeat: no hard seam
    return np.ascontiguousarray(cv2.resize(strip, (width_px, height_px),
                                           interpolation=cv2.INTER_AREA))


class Renderer:
    """Renders what a unit's camera sees.

    Parameters
    ----------
    camera, landmark : the scenario's specs.
    colours : {unit_id: (top_name, bottom_name)}
    seed : keys the lighting phase and the noise bank.
    """

    def __init__(self, camera: CameraSpec, landmark: LandmarkSpec,
                 colours: dict[int, tuple[str, str]], *, seed: int = 0):
        self.cam, self.lm = camera, landmark
        self.k = CameraIntrinsics.from_spec(camera)
        self.colours = {uid: (colour_bgr(t), colour_bgr(b)) for uid, (t, b) in colours.items()}
        self.body = np.array(BODY_BGR, dtype=np.float32)
        self.pano_w = max(camera.width_px + 1, round(2 * math.pi * self.k.fx_px))
        self.pano = _panorama(tuple(camera.background), camera.height_px, self.pano_w)
        rng = np.random.default_rng([seed, 0x5EED])
        self.light_phase = float(rng.uniform(0, 2 * math.pi))
        shape = (camera.height_px, camera.width_px, 3)
        self.noise = []
        self._noise_i: dict[int, int] = {}  # per camera: the renderer may serve several
        if camera.noise_sigma > 0:
            for _ in range(6):
                n = rng.normal(0.0, camera.noise_sigma, shape)
                self.noise.append((np.clip(n, 0, 255).astype(np.uint8),
                                   np.clip(-n, 0, 255).astype(np.uint8)))

    # -- geometry ---------------------------------------------------------------------------
    def _camera_frame(self, cam_xy, yaw, point_xy):
        dx, dy = point_xy[0] - cam_xy[0], point_xy[1] - cam_xy[1]
        c, s = math.cos(yaw), math.sin(yaw)
        return dx * c + dy * s, -dx * s + dy * c  # (forward, left)

    def project(self, cam_xy, yaw_rad, point_xyz):
        """Pixel (u, v) of a world point, or None behind the camera."""
        f, left = self._camera_frame(cam_xy, yaw_rad, point_xyz)
        if f <= 1e-6:
            return None
        return (self.k.cx_px - self.k.fx_px * left / f,
                self.k.cy_px - self.k.fy_px * (point_xyz[2] - self.cam.height_m) / f)

    def lighting(self, t_s: float) -> tuple[float, float]:
        """(brightness gain, light azimuth rad in the world) at ``t_s``."""
        w = 2 * math.pi * t_s / self.cam.lighting_period_s + self.light_phase
        return 1.0 + self.cam.lighting_amplitude * math.sin(w), 0.3 * w

    # -- drawing ----------------------------------------------------------------------------
    def _background(self, yaw):
        p0 = int(round(-yaw * self.k.fx_px - self.k.cx_px)) % self.pano_w
        w = self.cam.width_px
        if p0 + w <= self.pano_w:
            return self.pano[:, p0:p0 + w].copy()
        return np.concatenate([self.pano[:, p0:], self.pano[:, :p0 + w - self.pano_w]], axis=1)

    def _cylinder(self, img, cF, cL, *, radius, bands, light_fl):
        """Draw a vertical cylinder centred (cF forward, cL left) with colour ``bands``:
        list of (z_low_m, z_high_m, bgr)."""
        k, h, w = self.k, img.shape[0], img.shape[1]
        d = math.hypot(cF, cL)
        if cF <= radius + 0.02 or d <= radius:
            return
        half = math.asin(radius / d)
        centre = math.atan2(cL, cF)
        if abs(centre) - half > math.pi / 2 - 0.01:
            return
        u_lo = k.cx_px - k.fx_px * math.tan(min(centre + half, 1.5))
        u_hi = k.cx_px - k.fx_px * math.tan(max(centre - half, -1.5))
        c0, c1 = max(0, int(math.floor(u_lo))), min(w, int(math.ceil(u_hi)) + 1)
        if c0 >= c1:
            return
        xn = (k.cx_px - (np.arange(c0, c1) + 0.5)) / k.fx_px
        a = 1.0 + xn * xn
        b = cF + xn * cL
        disc = b * b - a * (d * d - radius * radius)
        cols = disc > 0
        if not cols.any():
            return
        s = np.where(cols, (b - np.sqrt(np.maximum(disc, 0.0))) / a, cF)  # cF: any finite
        # Lambert shading from the surface normal in the horizontal plane
        nF, nL = (s - cF) / radius, (s * xn - cL) / radius
        shade = 0.6 + 0.4 * np.clip(nF * light_fl[0] + nL * light_fl[1], 0.0, 1.0)
        z_all = [z for lo, hi, _ in bands for z in (lo, hi)]
        v_of = {z: k.cy_px - k.fy_px * (z - self.cam.height_m) / s for z in set(z_all)}
        vmin = min(np.min(np.where(cols, v_of[max(z_all)], np.inf)), h)
        vmax = max(np.max(np.where(cols, v_of[min(z_all)], -np.inf)), 0)
        r0, r1 = max(0, int(math.floor(vmin))), min(h, int(math.ceil(vmax)))
        if r0 >= r1:
            return
        rows = (np.arange(r0, r1) + 0.5)[:, None]
        region = img[r0:r1, c0:c1]
        for lo, hi, bgr in bands:
            mask = (rows >= v_of[hi][None, :]) & (rows < v_of[lo][None, :]) & cols[None, :]
            if mask.any():
                colour = np.clip(shade[:, None] * bgr[None, :], 0, 255).astype(np.uint8)
                np.copyto(region, colour[None], where=mask[:, :, None])

    def render(self, world, observer_id: int, pan_rad: float, *, t_s: float,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """BGR image (H, W, 3) uint8 seen by ``observer_id`` at pan angle ``pan_rad``."""
        me = world.pose(observer_id, t_s)
        yaw = me.phi_rad + pan_rad
        img = self._background(yaw)
        gain, light_az = self.lighting(t_s)
        lf = (math.cos(light_az - yaw), math.sin(light_az - yaw))
        lm = self.lm
        others = []
        for uid in world.unit_ids:
            if uid == observer_id or not world.present(uid, t_s):
                continue
            p = world.pose(uid, t_s)
            cF, cL = self._camera_frame((me.x_m, me.y_m), yaw, (p.x_m, p.y_m))
            others.append((math.hypot(cF, cL), uid, cF, cL))
        for _, uid, cF, cL in sorted(others, reverse=True):  # far first: near ones occlude
            self._cylinder(img, cF, cL, radius=lm.body_radius_m,
                           bands=[(0.0, lm.base_m, self.body)], light_fl=lf)
            if uid in self.colours:
                top, bottom = self.colours[uid]
                mid = lm.base_m + lm.height_m / 2
                self._cylinder(img, cF, cL, radius=lm.radius_m,
                               bands=[(lm.base_m, mid, bottom),
                                      (mid, lm.base_m + lm.height_m, top)],
                               light_fl=lf)
        if self.cam.blur_sigma_px > 0:  # the lens' spread: edges fall over a pixel or two
            img = cv2.GaussianBlur(img, (0, 0), self.cam.blur_sigma_px)
        if abs(gain - 1.0) > 1e-3:
            img = cv2.convertScaleAbs(img, alpha=gain)
        if self.noise:
            # never the same noise twice running: a still scene must not look like a frozen camera
            step = 1 + (int(rng.integers(len(self.noise) - 1)) if rng is not None else 0)
            i = (self._noise_i.get(observer_id, 0) + step) % len(self.noise)
            self._noise_i[observer_id] = i
            cv2.add(img, self.noise[i][0], dst=img)
            cv2.subtract(img, self.noise[i][1], dst=img)
        return img
