"""NumPy reference backend: docs/tracker-kernel.md, vectorised over T targets x N particles.

Every arithmetic step is float32 in the spec's order, so states agree with C and Warp to float
rounding and random draws agree bit for bit. Parameters are cast to float32 once (so
``s_max - s_min`` is a float32 difference, as in C). Estimates are accumulated in float64.
"""

from __future__ import annotations

import numpy as np

from colloc.tracker import rng
from colloc.tracker import search as search_mod
from colloc.tracker.backend import StateAccess, checked_step_inputs
from colloc.tracker.params import INIT_FRAME, PATTERN, PFParams

F32 = np.float32
_RESAMPLE_G = 0xFFFFFFFF  # resampling offset of target t uses g = 0xffffffff - t


class NumpyBackend(StateAccess):
    """The reference particle filter; same interface as the C and Warp backends.

    Parameters
    ----------
    targets : int
        Number of colour pairs T tracked on each frame.
    particles : int
        Particles per target N.
    seed : int
        RNG seed (uint32).
    params : PFParams or None
        Filter tunables (defaults if None).
    device : None
        Accepted for interface compatibility; must be None or "cpu".
    """

    name = "numpy"

    def __init__(self, targets: int, particles: int, seed: int = 0, *,
                 params: PFParams | None = None, device=None):
        if device not in (None, "cpu"):
            raise ValueError(f"numpy backend runs on the CPU only, not device={device!r}")
        if int(targets) < 1 or int(particles) < 1:
            raise ValueError("need targets >= 1 and particles >= 1")
        self.targets = int(targets)
        self.particles = int(particles)
        self.seed = int(seed) & 0xFFFFFFFF
        self.params = params if params is not None else PFParams()
        self.params.validate(self.particles)
        self.width = 0
        self.height = 0
        self._state = np.zeros((self.targets, 5, self.particles), dtype=np.float32)
        self._lost = np.ones(self.targets, dtype=np.uint8)
        g = (np.arange(self.targets, dtype=np.uint64)[:, None] * self.particles
             + np.arange(self.particles, dtype=np.uint64)[None, :])
        self._g = (g & 0xFFFFFFFF).astype(np.uint32)  # (T, N) global particle index
        self._config = None  # (lut, top, bottom, class tables) while the caller passes the same

    # --- kernel -------------------------------------------------------------------------
    def _uniform_reseed(self, keys):
        """Uniform positions and scales from draws k = 6, 7, 8 (init and reseed)."""
        p = self.params
        s_min, s_max = F32(p.scale_min_px), F32(p.scale_max_px)
        x = rng.uniform(rng.draw(keys, 6)) * F32(self.width)
        y = rng.uniform(rng.draw(keys, 7)) * F32(self.height)
        s = s_min + rng.uniform(rng.draw(keys, 8)) * (s_max - s_min)
        return x, y, s

    def init(self, width: int, height: int) -> None:
        """Spread every target's particles uniformly over a ``width`` x ``height`` image."""
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        keys = rng.particle_key(rng.frame_key(self.seed, INIT_FRAME), self._g)
        x, y, s = self._uniform_reseed(keys)
        self._state[:, 0] = x
        self._state[:, 1] = y
        self._state[:, 2:4] = 0.0
        self._state[:, 4] = s
        self._lost[:] = 1

    def _predict(self, keys) -> None:
        p = self.params
        st = self._state
        lost = self._lost.astype(bool)[:, None]
        sigma = np.where(lost, F32(p.sigma_pos_lost_px), F32(p.sigma_pos_px)).astype(np.float32)
        n = [rng.normal(rng.draw(keys, k)) for k in range(5)]
        x, y, vx, vy, s = st[:, 0], st[:, 1], st[:, 2], st[:, 3], st[:, 4]
        x = x + vx + sigma * n[0]
        y = y + vy + sigma * n[1]
        vx = F32(p.velocity_damping) * vx + F32(p.sigma_vel_px) * n[2]
        vy = F32(p.velocity_damping) * vy + F32(p.sigma_vel_px) * n[3]
        s = s * (F32(1.0) + F32(p.sigma_scale_rel) * n[4])
        s = np.minimum(np.maximum(s, F32(p.scale_min_px)), F32(p.scale_max_px))
        reseed = lost & (rng.uniform(rng.draw(keys, 5)) < F32(p.reseed_fraction))
        if reseed.any():
            rx, ry, rs = self._uniform_reseed(keys)
            x = np.where(reseed, rx, x)
            y = np.where(reseed, ry, y)
            vx = np.where(reseed, F32(0.0), vx)
            vy = np.where(reseed, F32(0.0), vy)
            s = np.where(reseed, rs, s)
        st[:, 0] = np.minimum(np.maximum(x, F32(0.0)), F32(self.width - 1))
        st[:, 1] = np.minimum(np.maximum(y, F32(0.0)), F32(self.height - 1))
        st[:, 2], st[:, 3], st[:, 4] = vx, vy, s

    def _class_tables(self, lut, top_mask, bottom_mask) -> np.ndarray:
        """(T, LUT_SIZE) uint8 class tables, kept while a read-only LUT and the same masks come."""
        key = (top_mask.tobytes(), bottom_mask.tobytes())
        c = self._config
        if c is not None and c[0] is lut and c[1] == key:
            return c[2]
        tables = np.stack([search_mod.class_table(lut, int(top_mask[t]), int(bottom_mask[t]))
                           for t in range(self.targets)])
        if not lut.flags.writeable:
            self._config = (lut, key, tables)
        return tables

    def _search(self, frame, lut, *, top_mask, bottom_mask, fkey, frame_index: int) -> None:
        """Spec "Search": a lost target's first K particles re-drawn around candidates."""
        if self.params.search_fraction <= 0 or not self._lost.any():
            return
        tables = self._class_tables(lut, top_mask, bottom_mask)
        for t in np.flatnonzero(self._lost):
            got = search_mod.search(frame, tables[t], self.params, fkey=fkey, t=int(t),
                                    particles=self.particles, frame_index=frame_index)
            if got is not None:
                k = got[0].size
                self._state[t, 0, :k], self._state[t, 1, :k] = got[0], got[1]
                self._state[t, 2:4, :k] = 0.0
                self._state[t, 4, :k] = got[2]

    def _hits(self, frame, lut, *, top_mask, bottom_mask) -> np.ndarray:
        """(T, N) bool: every above pixel carries the top bit and every below pixel the bottom."""
        x, y, s = self._state[:, 0], self._state[:, 1], self._state[:, 4]
        hit = np.ones(x.shape, dtype=bool)
        for mask, sign in ((top_mask, -1), (bottom_mask, 1)):
            m = mask.astype(np.uint16)[:, None]
            for px, py in PATTERN:
                ix = np.floor(x + px * s).astype(np.int64)
                iy = np.floor(y + py * s if sign > 0 else y - py * s).astype(np.int64)
                inside = (ix >= 0) & (ix < self.width) & (iy >= 0) & (iy < self.height)
                pix = frame[np.where(inside, iy, 0), np.where(inside, ix, 0)].astype(np.uint32)
                idx = ((pix[..., 0] >> 3) << 10) | ((pix[..., 1] >> 3) << 5) | (pix[..., 2] >> 3)
                hit &= inside & ((lut[idx] & m) != 0)
        return hit

    def _resample(self, weights, fkey) -> np.ndarray:
        """(T, N) int64 source indices of systematic resampling, exact in integers."""
        n = self.particles
        cum = np.cumsum(weights.astype(np.uint32), axis=1, dtype=np.uint32)
        src = np.empty(weights.shape, dtype=np.int64)
        i = np.arange(n, dtype=np.uint64)
        for t in range(self.targets):
            total = np.uint64(cum[t, -1])
            h = rng.draw(rng.particle_key(fkey, np.uint32(_RESAMPLE_G - t)), 0)
            r = (np.uint64(h) * total) >> np.uint64(32)
            pos = (i * total + r) // np.uint64(n)
            src[t] = np.searchsorted(cum[t], pos, side="right")
        return src

    def _estimate(self, hit) -> np.ndarray:
        p = self.params
        x = self._state[:, 0].astype(np.float64)
        y = self._state[:, 1].astype(np.float64)
        u, v = x.mean(axis=1), y.mean(axis=1)
        dx, dy = x - u[:, None], y - v[:, None]
        cxx, cxy, cyy = (dx * dx).mean(axis=1), (dx * dy).mean(axis=1), (dy * dy).mean(axis=1)
        spread = np.sqrt(largest_eigenvalue(cxx, cxy, cyy))
        scale = self._state[:, 4].astype(np.float64).mean(axis=1)
        hit_fraction = hit.sum(axis=1) / self.particles
        # thresholds compared at float32 precision, as the C and Warp kernels hold them
        detected = ((spread <= float(F32(p.spread_threshold_px)))
                    & (hit_fraction >= float(F32(p.min_hit_fraction))))
        self._lost[:] = ~detected
        return np.stack([u, v, spread, scale, hit_fraction, detected.astype(np.float64),
                         cxx, cxy, cyy], axis=1)

    def step(self, frame_bgr, lut, *, top_mask, bottom_mask, frame_index: int) -> np.ndarray:
        """Predict, weight, resample and estimate every target on one frame.

        Returns
        -------
        (T, 9) float64, columns ``params.DET_FIELDS``.
        """
        frame, lut, top_mask, bottom_mask = checked_step_inputs(
            self, frame_bgr, lut, top_mask=top_mask, bottom_mask=bottom_mask)
        fkey = rng.frame_key(self.seed, int(frame_index))
        keys = rng.particle_key(fkey, self._g)
        self._predict(keys)
        self._search(frame, lut, top_mask=top_mask, bottom_mask=bottom_mask, fkey=fkey,
                     frame_index=int(frame_index))
        hit = self._hits(frame, lut, top_mask=top_mask, bottom_mask=bottom_mask)
        p = self.params
        weights = np.where(hit, np.uint32(p.weight_hi), np.uint32(p.weight_lo))
        src = self._resample(weights, fkey)
        self._state[...] = np.take_along_axis(self._state, src[:, None, :], axis=2)
        return self._estimate(hit)


def largest_eigenvalue(cxx, cxy, cyy):
    """Largest eigenvalue of the symmetric 2x2 [[cxx, cxy], [cxy, cyy]], clipped at 0."""
    half_tr = 0.5 * (cxx + cyy)
    det_term = np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
    return np.maximum(half_tr + det_term, 0.0)
