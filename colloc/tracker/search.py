"""The global search of a lost target (docs/tracker-kernel.md, "Search"), in NumPy.

While a target is lost, a coarse grid over the whole frame is classified with its class table;
a grid point with the top colour whose lower neighbour has the bottom colour is a candidate
transition. The first K = floor(search_fraction * N) particles are then re-drawn around the
candidates (after predict, before the weights), so a landmark that reappears anywhere is tested
on the frame it comes back, instead of waiting for a uniform re-seed to land on it.

Exact in integers and float32 in the spec's order: the C kernel (colloc_pf_search) gives the
same candidates and seeds bit for bit; the Warp backend uses either on the host.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colloc.tracker import rng

F32 = np.float32
RUN_CAP = 8  # grid rows counted up and down from a candidate (its band-height estimate)
MAX_SIDE = 16383  # grid points a side beyond which the search is skipped (packing: j << 18)


def grid(width: int, height: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample columns and rows: step // 2 + k * step inside the image."""
    return (np.arange(step // 2, width, step, dtype=np.int64),
            np.arange(step // 2, height, step, dtype=np.int64))


def seed_count(search_fraction: float, particles: int) -> int:
    """K = floor(float32(search_fraction) * N), the product in double (as in C)."""
    return int(float(F32(search_fraction)) * particles)


def class_grid(frame: np.ndarray, classes: np.ndarray, step: int) -> np.ndarray:
    """(ny, nx) uint8 class bytes (bit 0 top, bit 1 bottom) of the grid's pixels."""
    xs, ys = grid(frame.shape[1], frame.shape[0], step)
    pix = frame[ys[:, None], xs[None, :]].astype(np.uint32)
    idx = ((pix[..., 0] >> 3) << 10) | ((pix[..., 1] >> 3) << 5) | (pix[..., 2] >> 3)
    return classes[idx]


def candidates(cls: np.ndarray, cap: int, parity: int = 0) -> np.ndarray:
    """Packed candidates (j << 18 | i << 4 | h) in row-major order, at most ``cap``.

    (i, j) is a candidate where grid point (i, j) has the top bit and (i, j + 1) the bottom bit,
    for the upper rows j of the frame's ``parity`` (j % 2 == parity: a transition lies between
    one row pair, so it is seen within two frames at half the cost);
    h = min(top run up from j, bottom run down from j + 1), each counted to RUN_CAP."""
    ny, nx = cls.shape
    if ny < 2:
        return np.zeros(0, dtype=np.uint32)
    top = (cls & 1) != 0
    bottom = (cls & 2) != 0
    cand = top[:-1] & bottom[1:]
    cand[(parity & 1) ^ 1::2] = False
    jj, ii = np.nonzero(cand)  # row-major order
    jj, ii = jj[:cap], ii[:cap]
    up = np.zeros(jj.shape, dtype=np.int64)
    down = np.zeros(jj.shape, dtype=np.int64)
    going_up = np.ones(jj.shape, dtype=bool)
    going_down = np.ones(jj.shape, dtype=bool)
    for k in range(RUN_CAP):
        ju, jd = jj - k, jj + 1 + k
        going_up &= ju >= 0
        going_up[going_up] &= top[ju[going_up], ii[going_up]]
        up += going_up
        going_down &= jd < ny
        going_down[going_down] &= bottom[jd[going_down], ii[going_down]]
        down += going_down
    h = np.minimum(up, down)
    return ((jj << 18) | (ii << 4) | h).astype(np.uint32)


@dataclass(frozen=True)
class SeedSpace:
    """Where a target's seeds may land: the search grid's pitch, the image, the scale range."""

    step_px: int  # grid pitch: candidate (i, j) is pixel (i, j) * step + step // 2
    width: int  # image size (seeds are clamped to [0, width - 1] x [0, height - 1])
    height: int
    scale_min_px: float  # the filter's scale range (PFParams.scale_min_px, scale_max_px)
    scale_max_px: float


def seeds(packed: np.ndarray, space: SeedSpace, k_seeds: int, *, fkey, g0: int):
    """(x, y, s) float32 of the first ``k_seeds`` particles of the target whose first global
    index is ``g0``; None without candidates."""
    m = packed.size
    if m == 0 or k_seeds == 0:
        return None
    i = np.arange(k_seeds, dtype=np.uint64)
    pick = (i * np.uint64(m)) // np.uint64(k_seeds) if m >= k_seeds else i % np.uint64(m)
    c = packed[pick.astype(np.int64)].astype(np.int64)
    h, gi, gj = c & 0xF, (c >> 4) & 0x3FFF, c >> 18
    keys = rng.particle_key(fkey, (np.uint64(g0) + i).astype(np.uint32))
    u9, u10, u11 = (rng.uniform(rng.draw(keys, k)) for k in (9, 10, 11))
    step = space.step_px
    fs = F32(step)
    x = (gi * step + step // 2).astype(np.float32) + (u9 - F32(0.5)) * fs
    y = (gj * step + step // 2).astype(np.float32) + u10 * fs
    s_lo, s_top = F32(space.scale_min_px), F32(space.scale_max_px)
    s_hi = np.minimum(((h + 1) * step).astype(np.float32) / F32(0.75), s_top)
    s = s_lo + u11 * np.maximum(s_hi - s_lo, F32(0.0))
    x = np.minimum(np.maximum(x, F32(0.0)), F32(space.width - 1))
    y = np.minimum(np.maximum(y, F32(0.0)), F32(space.height - 1))
    return x, y, s


def search(frame: np.ndarray, classes: np.ndarray, params, *, fkey, t: int, particles: int,
           frame_index: int):
    """Seeds (x, y, s) for target ``t`` on frame ``frame_index`` (``classes``: its class table,
    the LUT index -> bit 0 top | bit 1 bottom), or None (search off, grid too small, no
    candidate)."""
    step = int(params.search_step_px)
    k_seeds = seed_count(params.search_fraction, particles)
    h, w = frame.shape[:2]
    xs, ys = grid(w, h, step)
    if k_seeds == 0 or ys.size < 2 or xs.size == 0 or max(xs.size, ys.size) > MAX_SIDE:
        return None
    packed = candidates(class_grid(frame, classes, step), 2 * particles, frame_index & 1)
    space = SeedSpace(step, w, h, params.scale_min_px, params.scale_max_px)
    return seeds(packed, space, k_seeds, fkey=fkey, g0=t * particles)


def class_table(lut: np.ndarray, top_mask: int, bottom_mask: int) -> np.ndarray:
    """A target's class table: 1 where the LUT has a top bit, | 2 where it has a bottom bit."""
    lut = np.asarray(lut, dtype=np.uint16)
    return (((lut & np.uint16(top_mask)) != 0).astype(np.uint8)
            | (((lut & np.uint16(bottom_mask)) != 0).astype(np.uint8) << 1))


class HostSearch:
    """The search of every lost target on the host, for a backend whose state lives elsewhere
    (Warp): ``run`` fills ``counts`` (T,) int32 and ``seeds`` (T, 3, K) float32 (x, y, s of
    particles [0, K) of each target; count 0 where nothing is re-drawn). Uses the C kernel's
    colloc_pf_search where it is built, else this module's NumPy (the same numbers)."""

    def __init__(self, targets: int, particles: int, params, *, use_c: bool | None = None):
        self.targets, self.particles, self.params = int(targets), int(particles), params
        self.k_seeds = seed_count(params.search_fraction, self.particles)
        self.counts = np.zeros(self.targets, dtype=np.int32)
        self.seeds = np.zeros((self.targets, 3, max(self.k_seeds, 1)), dtype=np.float32)
        self._lib = None
        if use_c is not False:
            try:
                from colloc.tracker import native
                self._lib, self._ffi, self._native = native.lib, native.ffi, native
            except ImportError:
                if use_c:
                    raise
        self._config = None
        if self._lib is not None:
            n = self.particles
            self._cp = self._native.c_params(params)
            self._work = np.zeros(2 * n + 1, dtype=np.uint32)
            self._st = np.zeros((5, n), dtype=np.float32)
            self._seeded = self._ffi.new("uint32_t *")
            self._image = self._ffi.new("colloc_image *")

    @property
    def uses_c(self) -> bool:
        return self._lib is not None

    def _tables(self, lut, top_mask, bottom_mask):
        key = (top_mask.tobytes(), bottom_mask.tobytes())
        c = self._config
        if c is not None and c[0] is lut and c[1] == key:
            return c[2]
        if self._lib is not None:
            nbytes = self._lib.COLLOC_CLASS_BYTES
            tables = np.zeros(self.targets * nbytes, dtype=np.uint8)
            ptr = self._native._ptr
            lut_c = np.ascontiguousarray(lut, dtype=np.uint16)
            masks = [np.ascontiguousarray(m, dtype=np.uint16) for m in (top_mask, bottom_mask)]
            self._native.check("colloc_pf_classes", self._lib.colloc_pf_classes(
                ptr("const uint16_t *", lut_c), self.targets, ptr("const uint16_t *", masks[0]),
                ptr("const uint16_t *", masks[1]), ptr("uint8_t *", tables)))
            tables = tables.reshape(self.targets, nbytes)
        else:
            tables = np.stack([class_table(lut, int(top_mask[t]), int(bottom_mask[t]))
                               for t in range(self.targets)])
        if isinstance(lut, np.ndarray) and not lut.flags.writeable:
            self._config = (lut, key, tables)
        return tables

    def run(self, frame, lut, *, top_mask, bottom_mask, seed: int, frame_index: int, lost):
        self.counts[:] = 0
        if self.k_seeds == 0 or not np.any(lost):
            return
        tables = self._tables(lut, top_mask, bottom_mask)
        fkey = rng.frame_key(seed, frame_index)
        for t in np.flatnonzero(lost):
            t = int(t)
            if self._lib is not None:
                got = self._run_c(frame, tables[t], seed=seed, frame_index=frame_index, t=t)
            else:
                got = search(frame, tables[t], self.params, fkey=fkey, t=t,
                             particles=self.particles, frame_index=frame_index)
            if got is not None:
                k = got[0].size
                self.seeds[t, 0, :k], self.seeds[t, 1, :k], self.seeds[t, 2, :k] = got
                self.counts[t] = k

    def _run_c(self, frame, table, *, seed, frame_index, t):
        ffi, lib, ptr = self._ffi, self._lib, self._native._ptr
        frame = np.ascontiguousarray(frame)
        img = self._image
        img.pixels = ffi.from_buffer("const uint8_t[]", frame)
        img.width, img.height, img.row_stride = frame.shape[1], frame.shape[0], frame.strides[0]
        self._native.check("colloc_pf_search", lib.colloc_pf_search(
            self._cp, seed & 0xFFFFFFFF, frame_index & 0xFFFFFFFF, t, self.particles, img,
            ptr("const uint8_t *", table), ptr("uint32_t *", self._work),
            ptr("float *", self._st), self._seeded))
        k = int(self._seeded[0])
        if k == 0:
            return None
        return self._st[0, :k], self._st[1, :k], self._st[4, :k]
